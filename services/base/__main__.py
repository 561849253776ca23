"""Entry point: `python -m services.base` (same as `mobigrasp run base`)."""

import sys

from common.runtime.main import run_service
from services.base.service import BaseService

if __name__ == "__main__":
    sys.exit(run_service(BaseService, sys.argv[1:]))
