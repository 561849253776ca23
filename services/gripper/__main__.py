"""Entry point: `python -m services.gripper` (same as `mobigrasp run gripper`)."""

import sys

from common.runtime.main import run_service
from services.gripper.service import GripperService

if __name__ == "__main__":
    sys.exit(run_service(GripperService, sys.argv[1:]))
