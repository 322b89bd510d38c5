#!/usr/bin/env bash
# Set up the envs, lint, and run the tests: every test on numpy 1.26 (.venv), then the tests that
# need no bpy on numpy 2 (.venv-np2). Exits non-zero if any step fails.
set -uo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

# bench.txt brings pyFM, the independent reference some tests compare against.
bash scripts/setup.sh --numpy2 --bench || { echo "test.sh: setup failed" >&2; exit 1; }

summary=()
failed=0

.venv/bin/ruff check .
rc=$?
if ((rc == 0)); then summary+=("ruff check: ok"); else summary+=("ruff check: FAILED (exit $rc)"); failed=1; fi

np1=$(.venv/bin/python -c 'import numpy; print(numpy.__version__)')
.venv/bin/python -m pytest "$@"
rc=$?
main_rc=$rc
case $rc in
  0) summary+=(".venv (numpy $np1, all tests): passed") ;;
  5) summary+=(".venv (numpy $np1, all tests): FAILED, no tests collected"); failed=1 ;;
  *) summary+=(".venv (numpy $np1, all tests): FAILED (pytest exit $rc)"); failed=1 ;;
esac

np2=$(.venv-np2/bin/python -c 'import numpy; print(numpy.__version__)')
.venv-np2/bin/python -m pytest -m "not bpy" "$@"
rc=$?
case $rc in
  0) summary+=(".venv-np2 (numpy $np2, -m 'not bpy'): passed") ;;
  5)
    # Nothing left once the bpy tests are deselected is only a failure if the main run was empty too.
    if ((main_rc == 5)); then
      summary+=(".venv-np2 (numpy $np2, -m 'not bpy'): FAILED, no tests collected"); failed=1
    else
      summary+=(".venv-np2 (numpy $np2, -m 'not bpy'): no core tests selected")
    fi
    ;;
  *) summary+=(".venv-np2 (numpy $np2, -m 'not bpy'): FAILED (pytest exit $rc)"); failed=1 ;;
esac

echo
echo "== test.sh summary =="
printf '  %s\n' "${summary[@]}"
exit $failed
