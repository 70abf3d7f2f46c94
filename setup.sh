#!/usr/bin/env bash
# Make the project's virtual environment at .venv and install the package with its extras.
# EXTRAS picks the extras (default: everything the tests and benchmarks use).
set -euo pipefail
cd "$(dirname "$0")"
PYTHON="${PYTHON:-python3}"
EXTRAS="${EXTRAS:-train,pbt,planner,finetune,hub,bench,gym,sb3,tb,dev}"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[${EXTRAS}]"
echo "installed jaxgrid-planner[${EXTRAS}] into .venv"
