"""Settings of the voice service (units in the names; see `mobigrasp run voice --print-settings`)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from common.runtime.settings import ServiceSettings


class VoiceSettings(ServiceSettings):
    """Voice: speech to operator prompts."""

    audio_sources: tuple[str, ...] = Field(default=("bus",), description="where speech comes from: bus (voice/audio/*: the console's "
                                           "push-to-talk, remote microphones), microphone (sounddevice), file (audio_file, once)")
    microphone_device: str | None = Field(default=None, description="microphone: a PortAudio device name or index (default: the system's input)")
    microphone_rate_hz: int = Field(default=16000, ge=8000, le=48000, description="microphone: capture rate, Hz")
    audio_file: Path | None = Field(default=None, description="file: a WAV file played into the service at its own pace (demos)")
    recognizer: str = Field(default="pocketsphinx", description="speech recognizer: pocketsphinx (embedded, no download) or whisper (whisper_model_path)")
    whisper_model_path: Path | None = Field(default=None, description="whisper: a CTranslate2 Whisper model folder")
    fallback_lm: bool = Field(default=True, description="pocketsphinx: decode again with the free language model when the grammar's result is no whole command (always asks for confirmation)")
    places: dict[str, tuple[float, float, float]] = Field(default_factory=dict, description="named places for 'go to ...': name -> (x m, y m, yaw rad) in the map; every word in the dictionary")

    act_confidence: float = Field(default=0.6, ge=0.0, le=1.0, description="a grasp, bring or go-to at or above this confidence acts at once; below, the operator is asked to confirm")
    release_confidence: float = Field(default=0.75, ge=0.0, le=1.0, description="the same for release (opening the gripper drops what it holds)")
    stop_confidence: float = Field(default=0.2, ge=0.0, le=1.0, description="a stop or cancel at or above this confidence acts at once (a false stop is cheap, a missed one is not)")
    confirm_timeout_s: float = Field(default=15.0, gt=0.0, description="an unconfirmed command is dropped after this long, s")

    vad_threshold_db: float = Field(default=9.0, gt=0.0, le=40.0, description="voice activity: speech-band energy this far above the noise floor is speech, dB")
    vad_hangover_ms: float = Field(default=400.0, ge=100.0, le=3000.0, description="voice activity: this much silence ends an utterance, ms")
    vad_pre_roll_ms: float = Field(default=400.0, ge=0.0, le=1000.0, description="voice activity: audio kept before the onset, ms "
                                   "(measured: 260 ms lost word starts; 400 ms gave 43/60 right against 39/60)")
    vad_post_roll_ms: float = Field(default=300.0, ge=0.0, le=1000.0, description="voice activity: audio kept after the last voiced frame, ms (within the hang-over: no added latency)")
    max_utterance_s: float = Field(default=8.0, ge=1.0, le=30.0, description="an utterance is cut at this length, s")
    utterance_queue: int = Field(default=8, ge=1, le=64, description="utterances waiting for the recognizer; the oldest is dropped beyond, counted")
