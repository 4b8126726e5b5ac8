"""rwm-lab: a live-visualization lab for Reflexive World Models (RWM)."""

import os

# The lab draws MuJoCo scenes itself (viser) and never uses dm_control's OpenGL renderer;
# without this dm_control tries GLFW and warns about a missing DISPLAY on headless machines.
os.environ.setdefault("MUJOCO_GL", "disable")

__version__ = "0.1.0"
