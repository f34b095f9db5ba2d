"""datafarm: distribution-aligned task-and-motion planning data for fine-tuning VLA models."""

import os

# MuJoCo picks its OpenGL backend when it is first imported; offscreen EGL works on a
# CPU-only machine with Mesa. A user's own choice (e.g. MUJOCO_GL=osmesa) is kept.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
