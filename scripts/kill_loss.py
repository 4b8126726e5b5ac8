"""How many steps a recording cut by SIGKILL loses: `rwm-lab record` killed at random moments,
the steps it had made (counted by the process itself into a shared file) against the steps the
reader (`rwm_lab.sinks.readback`) recovers from what is on disk.

    .venv/bin/python scripts/kill_loss.py [--kills 6] [--scene pointmass-aftereffect]

Prints one line per kill and the largest loss; the README's "Errors, signals and files" quotes it.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = """
import mmap, struct, sys
import rwm_lab.sinks.record as record
counter = open(sys.argv[1], "r+b")
shared = mmap.mmap(counter.fileno(), 8)
call = record.RerunRecorder.__call__
def counted(self, r):
    call(self, r)
    shared[:8] = struct.pack("q", self.steps_seen)  # after the step is in the recorder
record.RerunRecorder.__call__ = counted
from rwm_lab.cli import main
sys.exit(main(sys.argv[2:]))
"""


def one_kill(scene: str, out: Path, counter: Path, after_s: float) -> tuple[int, int]:
    """(steps made, steps recovered) of one run killed `after_s` seconds after its first step."""
    from rwm_lab.sinks.readback import load_recording

    counter.write_bytes(b"\0" * 8)
    args = ["record", scene, "--steps", "10000000", "--out", str(out), "--overwrite",
            "--no-progress", "--set", "agent.fit_steps=1000"]  # fmt: skip
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(counter), *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    while struct.unpack("q", counter.read_bytes())[0] == 0:
        time.sleep(0.05)
    time.sleep(after_s)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    made = struct.unpack("q", counter.read_bytes())[0]
    return made, len(load_recording(out))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--kills", type=int, default=6)
    p.add_argument("--scene", default="pointmass-aftereffect")
    p.add_argument("--seed", type=int, default=0, help="of the kill times")
    a = p.parse_args()
    rng = random.Random(a.seed)
    worst = 0
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.kills):
            made, kept = one_kill(a.scene, Path(d) / "k.rrd", Path(d) / "n", rng.uniform(1, 8))
            worst = max(worst, made - kept)
            print(f"kill {k}: {made} steps made, {kept} recovered, {made - kept} lost")
    print(f"{a.scene}: at most {worst} steps lost over {a.kills} kills")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
