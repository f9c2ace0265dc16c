"""MuJoCo picks its OpenGL platform when it is first imported: on a Linux machine without a
display, offscreen EGL, so that rendering works without X (here and in every worker process).
Imported by ``avmc/__init__.py`` before anything imports MuJoCo; a MUJOCO_GL already set wins."""

import os
import sys

if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                             or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")
