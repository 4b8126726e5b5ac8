#!/usr/bin/env bash
# Set up rwm-lab on a fresh machine: a virtual environment in .venv with the package, its test
# tools, the CPU build of torch, and Debian's chromium for the real-browser test of the panel.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-liberation >/dev/null
  elif command -v sudo >/dev/null 2>&1; then
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-liberation >/dev/null
  else
    echo "note: chromium is not installed and cannot be installed without root: the browser test will fail" >&2
  fi
fi

python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
# torch first, pinned: the CPU build lies on disk; a looser requirement pulls a multi-GB CUDA build.
.venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e '.[test]'
echo "rwm-lab is set up in .venv"
