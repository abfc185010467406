#!/usr/bin/env bash
# The project's two-command set-up: `./go demo` runs the main job on the embedded default data,
# `./go test` runs the test suite. Each creates .venv (Python >= 3.12, the locked install from
# constraints.txt) when it is missing or out of date.
set -euo pipefail
cd "$(dirname "$0")"
VENV=${SSM_VENV:-.venv}

find_python() {
  # An ordinary machine has python3.12 (or newer) on PATH; this workplace has it behind pyenv,
  # whose shims answer "command not found" until pyenv is told which version to use.
  local cand
  for cand in python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 &&
       "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; then
      command -v "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])(\.|$)' | sort -V); do
      cand="$(pyenv prefix "$v")/bin/python"
      [ -x "$cand" ] && { echo "$cand"; return 0; }
    done
  fi
  echo "error: no Python >= 3.12 found (tried python3.12, python3.13, python3 and pyenv);" \
       "install Python 3.12 (VMTK's wheels need it) and run again" >&2
  return 1
}

ensure_venv() {
  local stamp="$VENV/.installed" want
  want=$(cat constraints.txt pyproject.toml | sha256sum | cut -c1-16)
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then return 0; fi
  if [ ! -x "$VENV/bin/python" ]; then
    local py; py=$(find_python)
    echo ">> creating $VENV with $("$py" --version 2>&1)"
    "$py" -m venv "$VENV"
  fi
  echo ">> installing the locked environment (constraints.txt) into $VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q -c constraints.txt -e ".[test]"
  echo "$want" > "$stamp"
}

cmd=${1:-}
shift || true
case "$cmd" in
  demo) ensure_venv; exec "$VENV/bin/ssm" run "$@" ;;
  test) ensure_venv
        # small matrices and 2 worker processes: one BLAS thread each is faster than two
        export OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1} OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
        # two pytest processes (SSM_TEST_PROCESSES=0: one), a test file's tests in one of them: a
        # file's module fixtures (a pipeline run, a cohort) are built once, not once per process
        exec "$VENV/bin/python" -m pytest -q --durations=15 \
          -n "${SSM_TEST_PROCESSES:-2}" --dist loadfile "$@" ;;
  env)  ensure_venv; echo "$VENV" ;;
  *) echo "usage: ./go demo [ssm run options] | ./go test [pytest options] | ./go env" >&2; exit 2 ;;
esac
