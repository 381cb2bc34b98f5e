"""UniLACT: depth-aware latent actions for vision-language-action policies."""

import os

# MuJoCo chooses its GL backend when first imported; offscreen EGL is what works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
