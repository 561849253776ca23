"""Entry point: `python -m services.safety` (same as `mobigrasp run safety`)."""

import sys

from common.runtime.main import run_service
from services.safety.service import SafetyService

if __name__ == "__main__":
    sys.exit(run_service(SafetyService, sys.argv[1:]))
