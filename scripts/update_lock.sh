#!/usr/bin/env bash
# Resolve requirements.lock again: exact versions, with every file's sha256, of pyproject.toml's
# dependencies, its [test] extra and scripts/lock.in, for Linux x86-64 and Python 3.11.
#
#   ./scripts/update_lock.sh                    after editing pyproject.toml: what is locked stays,
#                                               a new requirement gets its newest release
#   ./scripts/update_lock.sh --upgrade          every package to the newest release allowed
#   ./scripts/update_lock.sh --upgrade-package rerun-sdk    one package (repeat for more)
#
# Other arguments go to `uv pip compile`. torch's CPU wheel (the version scripts/lock.in names,
# from https://download.pytorch.org/whl/cpu/torch/) is looked up in $RWM_TORCH_WHEELS (default
# /opt/wheels). Then ./scripts/setup.sh installs what the lock says, and the tests show it works.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ -n "${UV:-}" ]; then
  uv="$UV"
elif [ -x .venv/bin/uv ]; then
  uv=.venv/bin/uv
elif command -v uv >/dev/null 2>&1; then
  uv=uv
else
  echo "update_lock.sh: uv not found; accepted: .venv/bin/uv (./scripts/setup.sh installs it), uv on PATH, or UV=/path/to/uv" >&2
  exit 2
fi
wheels="${RWM_TORCH_WHEELS:-/opt/wheels}"
torch_pin="$(sed -n 's/^torch==\([^ #]*\).*/\1/p' scripts/lock.in)"
if ! ls "$wheels"/torch-"$torch_pin"-*.whl >/dev/null 2>&1; then
  echo "update_lock.sh: no torch-$torch_pin wheel in $wheels; accepted: RWM_TORCH_WHEELS=DIR holding the file from https://download.pytorch.org/whl/cpu/torch/" >&2
  exit 2
fi

"$uv" pip compile pyproject.toml scripts/lock.in --extra test \
  --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
  --find-links "$wheels" --no-header --quiet -o requirements.lock "$@"
# a header without the machine's paths: how to update it and what it is for
{
  echo "# rwm-lab's locked set-up: every package's exact version and sha256 (Linux x86-64, Python 3.11)."
  echo "# Installed by ./scripts/setup.sh: pip install --require-hashes --only-binary :all: -r requirements.lock"
  echo "# Made by ./scripts/update_lock.sh (uv $("$uv" --version | cut -d' ' -f2)) from pyproject.toml [test] and scripts/lock.in; do not edit."
  cat requirements.lock
} >requirements.lock.new
mv requirements.lock.new requirements.lock
echo "requirements.lock: $(grep -c '^[a-z0-9]' requirements.lock) packages pinned with their hashes"
