"""Raw reward per agent step with the perturbation ON and OFF, from step-protocol runs.

`python -m rwm_lab.studies.onoff DIR [DIR ...]` reads the traces `rwm-lab experiment` keeps
(`<scene>-seed<S>-<condition>.npz`) in each folder and prints, per folder and condition, the
mean reward per agent step over the complete cycles' ON and OFF halves, the mean over seeds with
a seed-bootstrap 95% interval. Unlike the normalised numbers it compares agents with each other
(e.g. a domain-randomised agent with the shipped one), and it keeps the cycles in which No
Adaptation hardly drops, which the normalisation must leave out.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from rwm_lab.core.metrics import seed_bootstrap
from rwm_lab.studies.experiment import complete_cycles, cycle_means
from rwm_lab.studies.traces import Trace

NAME = re.compile(r"^(?P<scene>.+)-seed(?P<seed>\d+)-(?P<condition>.+)\.npz$")


def read_folder(folder: Path) -> dict[str, dict[int, Trace]]:
    """{condition: {seed: trace}} of the experiment traces in `folder`."""
    out: dict[str, dict[int, Trace]] = {}
    for path in sorted(folder.glob("*-seed*-*.npz")):
        m = NAME.match(path.name)
        if m is None:
            continue
        with np.load(path, allow_pickle=False) as d:
            fields = {k: d[k] for k in ("reward", "latent_error", "ac_norm", "on", "cycle")}
            wall = float(d["wall_s"]) if "wall_s" in d.files else 0.0
        out.setdefault(m["condition"], {})[int(m["seed"])] = Trace(**fields, wall_s=wall)
    return out


def on_off(traces: dict[int, Trace]) -> dict[str, tuple[float, float, float]]:
    """Mean ON and OFF reward per agent step over complete cycles, seeds as the unit."""
    on, off = [], []
    for t in traces.values():
        cycles = [cycle_means(t, k) for k in complete_cycles(t)]
        if cycles:
            on.append([np.mean([c["reward_on"] for c in cycles])])
            off.append([np.mean([c["reward_off"] for c in cycles])])
    return {
        "on": seed_bootstrap(on, np.mean, stages=1),
        "off": seed_bootstrap(off, np.mean, stages=1),
        "seeds": len(on),
    }


def report(folder: Path) -> str:
    """The ON and OFF reward of each condition in `folder`, one line each."""
    table = read_folder(folder)
    if not table:
        return f"{folder}: no experiment traces (<scene>-seed<S>-<condition>.npz)"
    lines = [f"{folder}: reward per agent step, mean over seeds [95%: one-stage seed bootstrap]"]
    for cond, traces in table.items():
        r = on_off(traces)
        on, off = r["on"], r["off"]
        lines.append(
            f"  {cond:16s} seeds {r['seeds']}  ON {on[0]:.3f} [{on[1]:.3f}, {on[2]:.3f}]  "
            f"OFF {off[0]:.3f} [{off[1]:.3f}, {off[2]:.3f}]"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.onoff` = `rwm-lab onoff`."""
    from rwm_lab.studies.options import alias

    return alias("onoff", argv)


if __name__ == "__main__":
    raise SystemExit(main())
