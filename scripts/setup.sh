#!/usr/bin/env bash
# Set up rwm-lab on a fresh machine: a virtual environment in .venv with the package, its test
# tools and the CPU build of torch, every one at the version requirements.lock pins; Debian's
# chromium for the real-browser test of the panel, and Debian's Mesa EGL for `rwm-lab video`
# (MuJoCo's renderer on the CPU).
#
# The browser is needed by one test only (tests/test_browser.py): if it cannot be installed
# (no root, no network, apt busy beyond the wait below) the set-up still finishes, with a note.
# apt waits for another process's dpkg lock for at most $RWM_APT_WAIT seconds (default 300).
set -euo pipefail
cd "$(dirname "$0")/.."

APT_WAIT="${RWM_APT_WAIT:-300}"
browser_note=""

apt_get() { # apt-get with a bounded wait for the dpkg lock, its output shown as it runs
  local sudo=()
  [ "$(id -u)" = 0 ] || sudo=(sudo)
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get -o DPkg::Lock::Timeout="$APT_WAIT" "$@"
}

# Mesa's EGL renders `rwm-lab video` on the CPU (MuJoCo's offscreen renderer, MUJOCO_GL=egl).
MESA_EGL="libegl1 libegl-mesa0 libgl1-mesa-dri"

install_browser() {
  if command -v chromium >/dev/null 2>&1 && { ldconfig -p 2>/dev/null | grep libEGL_mesa >/dev/null; }; then
    return 0
  fi
  if [ "$(id -u)" != 0 ] && ! command -v sudo >/dev/null 2>&1; then
    browser_note="chromium is not installed and cannot be installed without root"
    return 0
  fi
  echo "installing chromium (browser test) and Mesa's EGL (video) (apt; waits up to ${APT_WAIT} s for the dpkg lock)..."
  # shellcheck disable=SC2086 # MESA_EGL is a list of package names
  if apt_get update && apt_get install -y chromium fonts-liberation $MESA_EGL; then
    echo "chromium and Mesa's EGL installed"
  else
    browser_note="installing chromium and Mesa's EGL failed (apt exit $?): another process may hold the dpkg lock, or there is no network; re-run ./scripts/setup.sh later, or: apt-get install chromium fonts-liberation $MESA_EGL"
  fi
}

install_browser

echo "creating the virtual environment in .venv..."
python3 -m venv .venv
# Every package at the exact version and sha256 that requirements.lock names (scripts/update_lock.sh
# makes it), wheels only: the set-up docs/results.md names under its tables. torch is the CPU build
# from a local folder ($RWM_TORCH_WHEELS, default /opt/wheels) or else PyTorch's CPU index; a
# looser requirement would pull a multi-GB CUDA build.
wheels="${RWM_TORCH_WHEELS:-/opt/wheels}"
torch_version="$(sed -n 's/^torch==\([^ ]*\).*/\1/p' requirements.lock)"
torch_from=(--find-links "$wheels")
if ! ls "$wheels"/torch-"$torch_version"-*.whl >/dev/null 2>&1; then
  torch_from=(--extra-index-url https://download.pytorch.org/whl/cpu)
fi
echo "installing the locked packages (requirements.lock: torch $torch_version, rerun-sdk, the test tools)..."
.venv/bin/pip install --require-hashes --only-binary :all: "${torch_from[@]}" -r requirements.lock
echo "installing rwm-lab itself (editable, nothing more fetched)..."
.venv/bin/pip install --no-deps --no-build-isolation -e .
echo "rwm-lab is set up in .venv"
if [ -n "$browser_note" ]; then
  echo "note: $browser_note; everything else works, tests/test_browser.py is skipped and rwm-lab video needs those packages" >&2
fi
