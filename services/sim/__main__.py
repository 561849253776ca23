"""Entry point: `python -m services.sim` (same as `mobigrasp sim`)."""

import os
import sys

from common.runtime.main import run_service

if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering on the CPU (EGL; osmesa also works)
    from services.sim.service import SimService

    sys.exit(run_service(SimService, sys.argv[1:]))
