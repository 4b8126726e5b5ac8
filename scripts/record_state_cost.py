"""What the physics state per step (`replay/state`) costs a recording: file size and time.

Runs `rwm-lab record SCENE --steps N` with and without `--no-state`, alternating, `--repeats`
times each, and prints each run's wall time and file size and the medians side by side. A file's
size also depends on how often the recorder flushed (every 256 steps or 2 s of wall time), so
the state's own bytes are measured in each file with the state: the file written again by
`rerun rrd filter` with and without the `/replay/state` entity (the chunks are kept as they are).
On a busy machine a whole run's time varies by tens of percent, so `--sink-only` times the
recorder alone instead: one run's records fed to `RerunRecorder` with and without the state,
alternating, in one process.

    python scripts/record_state_cost.py [--scene walker-step] [--steps 2000] [--repeats 3]
        [--sink-only]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RWM_LAB = Path(sys.executable).with_name("rwm-lab")


def one_run(scene: str, steps: int, out: Path, with_state: bool) -> tuple[float, int]:
    cmd = [str(RWM_LAB), "record", scene, "--steps", str(steps), "--out", str(out)]
    cmd += ["--overwrite", "--no-progress", *([] if with_state else ["--no-state"])]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0, out.stat().st_size


def state_bytes(path: Path) -> tuple[int, int]:
    """(bytes of the file, bytes of its /replay/state chunks), both through `rerun rrd filter`."""
    rerun = Path(sys.executable).with_name("rerun")
    sizes = []
    for drop in ("/no/such/entity", "/replay/state"):
        out = path.with_suffix(f".{len(sizes)}.rrd")
        cmd = [str(rerun), "rrd", "filter", "--drop-entity", drop, str(path), "-o", str(out)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sizes.append(out.stat().st_size)
    return sizes[0], sizes[0] - sizes[1]


def sink_only(scene_name: str, steps: int, repeats: int) -> None:
    """Seconds to write one run's records with and without the state (the same records), the
    best of `repeats` each: on a shared machine the other jobs only ever add time."""
    from rwm_lab.config.process import configure_process
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.run import run
    from rwm_lab.sim.session import Session
    from rwm_lab.sinks.record import RerunRecorder

    configure_process()
    session = Session(load_scene(scene_name))
    records: list = []
    run(session, steps, [records.append])
    times: dict[bool, list[float]] = {True: [], False: []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(repeats):
            for with_state in (True, False):
                out = Path(tmp) / f"{with_state}-{i}.rrd"
                t0 = time.perf_counter()
                rec = RerunRecorder(out, session.scene, session.env.actuator_names,
                                    env=session.env, state=with_state)  # fmt: skip
                for r in records:
                    rec(r)
                rec.close()
                times[with_state].append(time.perf_counter() - t0)
    t1, t0 = (min(times[k]) for k in (True, False))
    print(
        f"{scene_name}, the recorder alone, {steps} records, best of {repeats}: with the "
        f"state {t1:.2f} s, without {t0:.2f} s ({1e6 * (t1 - t0) / steps:+.0f} us per step, "
        f"the run itself {session.env.control_dt * 1e3:.0f} ms of simulated time per step)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="walker-step")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sink-only", action="store_true", help="time the recorder alone")
    args = ap.parse_args()
    if args.sink_only:
        sink_only(args.scene, args.steps, max(args.repeats, 7))
        return 0
    runs: dict[bool, list[tuple[float, int]]] = {True: [], False: []}
    shares = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for with_state in (True, False):
                out = Path(tmp) / f"{'state' if with_state else 'nostate'}-{i}.rrd"
                t, size = one_run(args.scene, args.steps, out, with_state)
                runs[with_state].append((t, size))
                if with_state:
                    shares.append(state_bytes(out))
                label = "with state   " if with_state else "--no-state   "
                print(f"{label} run {i}: {t:6.1f} s  {size / 1e6:7.3f} MB", flush=True)
    med = {k: (statistics.median(t for t, _ in v), statistics.median(s for _, s in v))
           for k, v in runs.items()}  # fmt: skip
    (t1, s1), (t0, s0) = med[True], med[False]
    total = statistics.median(t for t, _ in shares)
    state = statistics.median(s for _, s in shares)
    print(
        f"{args.scene}, {args.steps} steps, median of {args.repeats}: with the state "
        f"{s1 / 1e6:.3f} MB in {t1:.1f} s, without {s0 / 1e6:.3f} MB in {t0:.1f} s "
        f"({100 * (t1 / t0 - 1):+.0f}% time); replay/state is {state / 1e3:.0f} kB of "
        f"{total / 1e6:.3f} MB ({100 * state / (total - state):.0f}% added, "
        f"{state / args.steps:.0f} bytes per step)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
