"""Our own MuJoCo Franka scenes (R1 push the heavy box, R2 wipe the whiteboard).

Headless rendering: MuJoCo picks its GL backend when it is first imported, so the default (EGL) is
set here, before any ``import mujoco``. Set ``MUJOCO_GL=osmesa`` for software rendering.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
