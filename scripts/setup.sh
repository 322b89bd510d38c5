#!/usr/bin/env bash
# Create the dev environments (idempotent; fast when already set up).
#   .venv      Python 3.11, numpy 1.26: requirements/core.txt + dev.txt + blender.txt (bpy 5.0.1, the Blender
#              4.2-5.0 line) (+ bench.txt with --bench)
#   .venv-np2  Python 3.11, numpy 2.x:  requirements/core-numpy2.txt + dev.txt (only with --numpy2)
# An env is reinstalled only when the hash of its requirement files differs from its stamp.
# Set PYTHON311 to use a particular interpreter.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

usage() { echo "usage: bash scripts/setup.sh [--bench] [--numpy2]" >&2; }

with_bench=0
with_numpy2=0
for arg in "$@"; do
  case "$arg" in
    --bench) with_bench=1 ;;
    --numpy2) with_numpy2=1 ;;
    -h | --help) usage; exit 0 ;;
    *) usage; echo "setup.sh: unknown option '$arg'" >&2; exit 2 ;;
  esac
done

python311="${PYTHON311:-python3.11}"
if ! command -v "$python311" >/dev/null 2>&1 \
  || ! "$python311" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' >/dev/null 2>&1; then
  echo "setup.sh: no Python 3.11 at '$python311'. Blender 4.2-5.0 runs Python 3.11, and so do the dev" >&2
  echo "          envs: install python3.11 or set PYTHON311=/path/to/python3.11." >&2
  exit 1
fi

# setup_env DIR REQUIREMENT_FILE...
setup_env() {
  local env_dir="$1"
  shift
  local stamp="$env_dir/.roifmap-requirements.sha256"
  local want
  want="$(cat "$@" | sha256sum | cut -d' ' -f1) $*"

  if [[ -e "$env_dir" ]]; then
    if ! "$env_dir/bin/python" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' >/dev/null 2>&1; then
      echo "setup.sh: $env_dir exists but is not a working Python 3.11 venv; remove it and rerun." >&2
      return 1
    fi
  else
    echo "setup.sh: creating $env_dir"
    "$python311" -m venv "$env_dir"
  fi

  if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    echo "setup.sh: $env_dir up to date"
    return 0
  fi

  echo "setup.sh: installing $* into $env_dir"
  local pip_args=()
  local req
  for req in "$@"; do pip_args+=(-r "$req"); done
  rm -f "$stamp"
  "$env_dir/bin/python" -m pip install --quiet --disable-pip-version-check "${pip_args[@]}"
  echo "$want" >"$stamp"
}

main_reqs=(requirements/core.txt requirements/dev.txt requirements/blender.txt)
if ((with_bench)); then main_reqs+=(requirements/bench.txt); fi
setup_env .venv "${main_reqs[@]}"

if ((with_numpy2)); then
  setup_env .venv-np2 requirements/core-numpy2.txt requirements/dev.txt
fi
