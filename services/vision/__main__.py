"""Entry point: `python -m services.vision` (same as `mobigrasp run vision`)."""

import sys

from common.runtime.main import run_service
from services.vision.service import VisionService

if __name__ == "__main__":
    sys.exit(run_service(VisionService, sys.argv[1:]))
