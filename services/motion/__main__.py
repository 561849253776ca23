"""Entry point: `python -m services.motion` (same as `mobigrasp run motion`)."""

import sys

from common.runtime.main import run_service
from services.motion.service import MotionService

if __name__ == "__main__":
    sys.exit(run_service(MotionService, sys.argv[1:]))
