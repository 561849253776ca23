"""Entry point: `python -m services.voice` (same as `mobigrasp run voice`)."""

import sys

from common.runtime.main import run_service
from services.voice.service import VoiceService

if __name__ == "__main__":
    sys.exit(run_service(VoiceService, sys.argv[1:]))
