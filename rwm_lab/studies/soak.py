"""Soak benchmark (not a test): record many agent steps of the point mass and watch memory.

    python -m rwm_lab.studies.soak [--steps 1000000] [--out FILE.rrd] [--scene SCENE]

Runs `sim.run` with the rerun recorder (the same sinks as `rwm-lab record`) and prints the
process's resident set size (RSS) at the start of the run (after the session is built), at
every tenth of the run, and at the end, with the change in percent; a flat line (within 5%)
means nothing accumulates per step. Then `rerun rrd verify` is the check of the file.
"""

from __future__ import annotations

import time
from pathlib import Path


def rss_mib() -> float:
    """Resident set size of this process, MiB (Linux /proc)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def soak(scene_name: str, steps: int, out: Path, overrides: list[str]) -> dict:
    from rwm_lab.config.process import configure_process

    configure_process()
    from rwm_lab.config.scene import load_scene
    from rwm_lab.sim.preflight import build_session
    from rwm_lab.sim.run import run
    from rwm_lab.sinks.record import RerunRecorder

    scene = load_scene(scene_name, overrides)
    session = build_session(scene)
    recorder = RerunRecorder(out, session.scene, session.env.actuator_names)
    start = rss_mib()
    t0 = time.perf_counter()
    print(f"start: RSS {start:.1f} MiB, {steps} steps of {scene.name} -> {out}", flush=True)
    tenth = max(steps // 10, 1)
    done = 0
    samples = []
    try:
        while done < steps:
            n = min(tenth, steps - done)
            done += run(session, n, [recorder])
            rss = rss_mib()
            samples.append(rss)
            rate = done / (time.perf_counter() - t0)
            print(f"{done:>9d} steps  RSS {rss:7.1f} MiB  {rate:6.0f} steps/s", flush=True)
    finally:
        recorder.close()
    end = rss_mib()
    change = 100.0 * (end - start) / start
    # the first tenth warms caches and rerun's buffers: the flatness that matters is after it
    settled = 100.0 * (end - samples[0]) / samples[0] if samples else float("nan")
    result = {
        "steps": done,
        "rss_start_mib": start,
        "rss_end_mib": end,
        "change_pct": change,
        "change_after_first_tenth_pct": settled,
        "seconds": time.perf_counter() - t0,
        "file_bytes": out.stat().st_size,
    }
    print(
        f"end: RSS {end:.1f} MiB ({change:+.1f}% from the start, {settled:+.1f}% after the "
        f"first tenth), {result['seconds']:.0f} s, file {result['file_bytes'] / 2**20:.1f} MiB",
        flush=True,
    )
    return result


def main(argv: list[str] | None = None) -> int:
    """`python -m rwm_lab.studies.soak` = `rwm-lab soak`."""
    from rwm_lab.studies.options import alias

    return alias("soak", argv)


if __name__ == "__main__":
    raise SystemExit(main())
