"""Screenshots of recordings in rerun's own web viewer: docs/figures/rerun-viewer-<scene>.png.

    .venv/bin/python scripts/rerun_screenshots.py [--only SCENE[,SCENE...]] [--rrd-dir DIR]
        [--figures docs/figures] [--wait 25] [--reuse]

For each scene below: `rwm-lab record SCENE --steps N [--twin] --out DIR/<scene>.rrd`, then
`rerun rrd verify` on the file, then `rerun --web-viewer ... FILE.rrd` (viewer and data served
on 127.0.0.1 only) opened in headless chromium with software WebGL, a screenshot after the
stream has arrived (the time cursor at the last step), saved as a palette PNG. `--reuse` keeps a
recording already in DIR. The viewer draws on a canvas: what a view holds is tested from the
blueprint (tests/test_record_layout.py); these pictures are for a person to look at.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SHOTS = {
    "pointmass-aftereffect": ["--steps", "3000", "--twin"],
    "walker-step": ["--steps", "1500", "--twin"],
    "humanoid-stand": ["--steps", "1500"],
}
"""Scene -> `rwm-lab record` options of its screenshot (short runs; walker-step's perturbation
is OFF for its first 2,500 steps, so its screenshot shows the unperturbed walk and its twin)."""
VIEWER_PORT, GRPC_PORT = 19090, 19876
SIZE = (1600, 1000)
CHROMIUM_ARGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def record(scene: str, out: Path, reuse: bool) -> None:
    if not (reuse and out.exists()):
        cmd = [str(BIN / "rwm-lab"), "record", scene, *SHOTS[scene], "--no-progress"]
        cmd += ["--out", str(out), "--overwrite"]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=ROOT)
    subprocess.run([str(BIN / "rerun"), "rrd", "verify", str(out)], check=True)


def _wait_port(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise RuntimeError(f"rerun's viewer did not listen on port {port} within {timeout:.0f} s")


def screenshot(rrd: Path, png: Path, wait_s: float) -> None:
    from playwright.sync_api import sync_playwright

    for port in (VIEWER_PORT, GRPC_PORT):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                raise RuntimeError(f"port {port} is taken (another rerun viewer?); free it first")
    viewer = subprocess.Popen(
        [str(BIN / "rerun"), "--web-viewer", "--web-viewer-port", str(VIEWER_PORT)]
        + ["--port", str(GRPC_PORT), "--bind", "127.0.0.1", str(rrd)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_port(VIEWER_PORT)
        _wait_port(GRPC_PORT)
        url = (
            f"http://127.0.0.1:{VIEWER_PORT}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A"
            f"{GRPC_PORT}%2Fproxy"
        )
        pw = sync_playwright().start()
        try:
            browser = pw.chromium.launch(
                executable_path="/usr/bin/chromium", headless=True, args=CHROMIUM_ARGS
            )
            # software WebGL draws every frame on the CPU: a small page loads the stream
            # several times faster, then the full size is drawn from the loaded data
            page = browser.new_page(viewport={"width": 320, "height": 200})
            page.goto(url, timeout=60_000)
            time.sleep(wait_s)  # a canvas: nothing in the page says the stream has arrived
            page.set_viewport_size({"width": SIZE[0], "height": SIZE[1]})
            time.sleep(8)
            raw = png.with_suffix(".raw.png")
            page.screenshot(path=str(raw))
            browser.close()
        finally:
            pw.stop()
    finally:  # `rerun` is a launcher: its viewer runs in the same new process group
        try:
            os.killpg(viewer.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        viewer.wait(timeout=10)
    img = Image.open(raw).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    img.save(png, optimize=True)
    raw.unlink()
    print(f"wrote {png} ({png.stat().st_size // 1024} kB)", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default=",".join(SHOTS), help="comma-separated scenes")
    p.add_argument("--rrd-dir", type=Path, default=Path("/tmp/rwm-lab-rerun-shots"))
    p.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures")
    p.add_argument("--wait", type=float, default=25.0, help="seconds to let the viewer load")
    p.add_argument("--reuse", action="store_true", help="keep recordings already in --rrd-dir")
    args = p.parse_args(argv)
    scenes = [s for s in args.only.split(",") if s]
    unknown = [s for s in scenes if s not in SHOTS]
    if unknown:
        p.error(f"unknown scene(s) {unknown}; accepted: {', '.join(SHOTS)}")
    args.rrd_dir.mkdir(parents=True, exist_ok=True)
    for scene in scenes:
        rrd = args.rrd_dir / f"{scene}.rrd"
        record(scene, rrd, args.reuse)
        screenshot(rrd, args.figures / f"rerun-viewer-{scene}.png", args.wait)
    return 0


if __name__ == "__main__":
    sys.exit(main())
