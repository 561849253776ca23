"""The voice service process: wiring between the bus and the voice logic.

Only the runtime (liveliness, heartbeat, probes, settings, graceful stop) is here so far; the
capability lands with issue #8, and until then the heartbeat says so (``degraded``).
"""

from __future__ import annotations

from common.runtime.service import Service
from services.voice.config import VoiceSettings


class VoiceService(Service[VoiceSettings]):
    """Voice: speech to operator prompts."""

    name = "voice"
    settings_type = VoiceSettings
    capability_issue = 8
