#!/usr/bin/env bash
# The Python package's check: a virtual environment with maturin, numpy, gymnasium, pytest,
# mcap and jsonschema (the recording test reads runs back with them, runtime/tests/recording.rs)
# and torch (the CPU wheel where PyTorch's CPU index is reachable, else PyPI's), the package
# built and installed from this folder, then its tests. Prints the total time at the end.
#
#   bash trainer/python/ci.sh
#
# RALLY_VENV: where the venv lives (default: $TMPDIR/rally-python-venv; made if missing and
# reused otherwise, so a second run installs nothing new). CARGO_TARGET_DIR is honoured.
set -euo pipefail

start=$(date +%s)
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
venv=${RALLY_VENV:-${TMPDIR:-/tmp}/rally-python-venv}
python=${PYTHON:-python3}

step() { echo "ci.sh: $* ($(( $(date +%s) - start )) s)"; }

if [[ ! -x "$venv/bin/python" ]]; then
    step "creating $venv"
    "$python" -m venv "$venv"
fi
# shellcheck disable=SC1091
source "$venv/bin/activate"
# No wheel cache: torch's wheels are gigabytes and are installed once per venv.
pip_quiet=(--quiet --disable-pip-version-check --no-cache-dir)

step "installing maturin, numpy, gymnasium, pytest, mcap, jsonschema"
python -m pip install "${pip_quiet[@]}" maturin numpy gymnasium pytest mcap jsonschema

if python -c "import torch" 2>/dev/null; then
    step "torch already installed"
else
    step "installing torch"
    python -m pip install "${pip_quiet[@]}" --timeout 15 --retries 0 torch \
        --index-url https://download.pytorch.org/whl/cpu \
        || { step "CPU index unreachable: torch from PyPI"; python -m pip install "${pip_quiet[@]}" torch; }
fi
# PyPI's torch brings triton, the GPU kernel compiler (~1 GB); the CPU checks here never
# import it, and the check machine's disk is small.
if python -m pip show triton >/dev/null 2>&1; then
    step "removing triton (unused on CPU)"
    python -m pip uninstall --quiet --yes triton
fi

step "building and installing rally (release)"
python -m pip install "${pip_quiet[@]}" --no-build-isolation --force-reinstall --no-deps "$here"

# rally.evaluate is compared with `trainer eval --json` when a trainer binary newer than
# every Rust source it is built from is at hand (the workspace's release build makes one).
repo=$(cd "$here/../.." && pwd)
trainer_bin="${CARGO_TARGET_DIR:-$repo/target}/release/trainer"
if [[ -z "${RALLY_TRAINER:-}" && -x "$trainer_bin" ]] \
    && [[ -z "$(find "$repo/trainer" "$repo/sim-process" "$repo/policy-process" "$repo/shm-schemas" \
        "$repo/runtime" -path "$here" -prune -o -name '*.rs' -newer "$trainer_bin" -print -quit)" ]]; then
    export RALLY_TRAINER="$trainer_bin"
fi

step "running pytest${RALLY_TRAINER:+ (trainer eval comparison with $RALLY_TRAINER)}"
cd "$here"
status=0
python -m pytest tests -q -p no:cacheprovider || status=$?
step "total"
exit "$status"
