"""rwm-lab: a live-visualization lab for Reflexive World Models (RWM)."""

import os

# The lab draws MuJoCo scenes itself (viser) and never uses dm_control's OpenGL renderer;
# without this dm_control tries GLFW and warns about a missing DISPLAY on headless machines.
os.environ.setdefault("MUJOCO_GL", "disable")

# NumPy's OpenBLAS would start a thread per core for the hot path's small matrix products (F's
# Jacobian, 256 x 21): on this 2-core machine, with anything else running, the threads wait on
# each other and a humanoid step took 8.1 ms instead of 2.5 ms. One thread, as torch's. The
# environment variable covers a fresh process; threadpoolctl one whose NumPy is already loaded.
# (Results are bitwise the same either way: tests/test_fastmlp.py checks the Jacobian.)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from threadpoolctl import threadpool_limits

threadpool_limits(1, user_api="blas")

__version__ = "0.1.0"
