"""Entry point: `python -m services.console` (same as `mobigrasp run console`)."""

import sys

from common.runtime.main import run_service
from services.console.service import ConsoleService

if __name__ == "__main__":
    sys.exit(run_service(ConsoleService, sys.argv[1:]))
