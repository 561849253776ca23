"""Entry point: `python -m services.sim` (same as `mobigrasp sim`)."""

import sys

from common.runtime.main import run_service

if __name__ == "__main__":
    from services.sim.service import SimService

    sys.exit(run_service(SimService, sys.argv[1:]))
