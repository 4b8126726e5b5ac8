"""Process-wide settings the lab's entry points (CLI, panel, studies, benchmarks) make once.

A library import changes nothing; `configure_process()` is called by whatever starts a run.
"""

from __future__ import annotations

import os


def configure_process() -> None:
    """One BLAS and one torch thread, denormals flushed, dm_control's renderer off.

    - NumPy's OpenBLAS would start a thread per core for the hot path's small matrix products
      (F's Jacobian, 256 x 21): on a 2-core machine with anything else running, the threads wait
      on each other (a humanoid step took 8.1 ms instead of 2.5 ms). Results are bitwise the
      same either way (tests/test_fastmlp.py checks the Jacobian).
    - The per-step networks are tiny: more torch threads only add contention.
    - While the model error is ~1e-17 (the point mass unperturbed), Adam's moments decay into
      denormal floats and the 2x512 update slows ~3x.
    - The lab draws MuJoCo scenes itself (viser) and never uses dm_control's OpenGL renderer.
    """
    os.environ.setdefault("MUJOCO_GL", "disable")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
