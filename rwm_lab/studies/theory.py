"""Theorem 1 checked live: `python -m rwm_lab.studies.theory SCENE [--steps N] [--out-dir DIR]`.

Runs the scene's step protocol with its controller through `run`, Theorem 1's gauge
(`rwm_lab.sinks.theorem1_gauge.TheorySink`) filling in every step, and draws the theorem's bound
`sqrt(epsilon^2 + P^2 / alpha^2)` against the measured `||e||`, with L, alpha, P and where the
assumption `alpha > L P` holds; writes `<scene>-theory.png` and `<scene>-theory.json` (medians
of each quantity with the perturbation ON and OFF, and the share of steps where the assumption
holds and where the error stays under the bound). Also times the loop with and without the gauge.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from rwm_lab.config.scene import load_scene
from rwm_lab.sim.conditions import condition_session
from rwm_lab.sim.run import run
from rwm_lab.sinks.theorem1_gauge import TheorySink


def measure(scene_name: str, steps: int, overrides: list[str], seed: int | None) -> dict:
    scene = load_scene(scene_name, overrides)
    seed = scene.run.seed if seed is None else seed
    session = condition_session(scene, scene.controller.name, seed)
    gauge = TheorySink(session)
    on: list[bool] = []
    t0 = time.perf_counter()
    run(session, steps, [gauge, lambda r: on.append(r.perturbation_on)])
    with_gauge = (time.perf_counter() - t0) / steps
    plain = condition_session(scene, scene.controller.name, seed)
    t0 = time.perf_counter()
    run(plain, steps)
    without = (time.perf_counter() - t0) / steps
    cols = {k: np.asarray(v, dtype=float) for k, v in gauge.columns.items()}
    on_arr = np.asarray(on)[cols["step"].astype(int)]
    summary = {
        "scene": scene.name,
        "controller": scene.controller.name,
        "seed": seed,
        "steps": steps,
        "ms_per_step_with_gauge": with_gauge * 1e3,
        "ms_per_step_without": without * 1e3,
        "phases": {},
    }
    for phase, mask in (("on", on_arr), ("off", ~on_arr)):
        if not mask.any():
            continue
        row = {
            k: float(np.nanmedian(cols[k][mask]))
            for k in ("L", "alpha", "epsilon", "P", "bound", "error_norm")
        }
        row["assumption_holds_share"] = float(np.mean(cols["assumption_holds"][mask]))
        row["error_under_bound_share"] = float(
            np.mean(cols["error_norm"][mask] <= cols["bound"][mask])
        )
        row["steps"] = int(mask.sum())
        summary["phases"][phase] = row
    return {"summary": summary, "columns": cols, "on": on_arr}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c, on, s = result["columns"], result["on"], result["summary"]
    x = c["step"]
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)

    def shade(ax):
        edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            ax.axvspan(
                x[a],
                x[min(b, len(x) - 1)],
                color="#f3d9c4",
                zorder=0,
                label="perturbation ON" if a == edges[0] else None,
            )

    ax = axes[0]
    shade(ax)
    ax.semilogy(x, c["error_norm"], lw=0.6, color="#c03030", label="measured ||e||")
    ax.semilogy(x, c["bound"], lw=1.0, color="k", label="bound sqrt(eps^2 + P^2/alpha^2)")
    ax.semilogy(x, c["epsilon"], lw=0.8, ls="--", color="grey", label="epsilon (F's error)")
    ax.set_ylabel("latent units (log)")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(
        f"{s['scene']}: Theorem 1's bound vs the measured control error "
        f"({s['controller']}, seed {s['seed']})"
    )
    ax = axes[1]
    shade(ax)
    ax.semilogy(x, c["L"], lw=1.2, ls="--", label="L = ||dF/da|| (dashed)")
    ax.semilogy(x, c["alpha"], lw=0.8, label="alpha = sigma_min(dF/da)")
    ax.semilogy(x, np.maximum(c["P"], 1e-6), lw=0.8, label="P = ||a_eff - a|| (1e-6 floor)")
    ax.set_ylabel("action / latent units (log)")
    ax.legend(fontsize=8, loc="upper right")
    ax = axes[2]
    shade(ax)
    ratio = c["alpha"] / np.maximum(c["L"] * c["P"], 1e-12)
    ax.semilogy(
        x,
        np.clip(ratio, 1e-3, 1e3),
        lw=0.8,
        color="#3060c0",
        label="alpha / (L P), clipped to [1e-3, 1e3]",
    )
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="assumption alpha > L P holds above")
    ax.set_ylabel("ratio (log)")
    ax.set_xlabel("agent step")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.theory` = `rwm-lab theory`."""
    from rwm_lab.studies.options import alias

    return alias("theory", argv)


if __name__ == "__main__":
    raise SystemExit(main())
