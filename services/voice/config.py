"""Settings of the voice service (units in the names; see `mobigrasp run voice --print-settings`)."""

from __future__ import annotations

from common.runtime.settings import ServiceSettings


class VoiceSettings(ServiceSettings):
    """Voice: speech to operator prompts."""
