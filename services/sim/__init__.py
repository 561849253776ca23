"""The digital twin: MuJoCo physics and rendering of the robot, its room and its sensors.

Every module that loads MuJoCo lives in this package, so the rendering backend is chosen here,
once, before MuJoCo loads: EGL (headless, on the CPU with Mesa) unless ``MUJOCO_GL`` is set."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
