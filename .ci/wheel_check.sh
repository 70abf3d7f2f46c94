#!/usr/bin/env bash
# CI: build the wheel, install it into a fresh virtual environment with only its core dependencies, and run the
# console scripts from a directory outside the repository, so nothing is imported from the checkout.
# Usage: bash .ci/wheel_check.sh   (PYTHON picks the interpreter of the fresh venv, default python3)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO="$PWD"
PYTHON="${PYTHON:-python3}"
BUILD_PYTHON="${BUILD_PYTHON:-$REPO/.venv/bin/python}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
start=$SECONDS

"$BUILD_PYTHON" -m pip wheel --quiet --no-deps . -w "$WORK/dist"
WHEEL="$(ls "$WORK"/dist/jaxgrid_planner-*.whl)"
echo "built $(basename "$WHEEL")"

"$PYTHON" -m venv "$WORK/venv"
VPY="$WORK/venv/bin/python"
"$VPY" -m pip install --quiet "$WHEEL"  # the core dependencies only: jax, flax, numpy, pillow, imageio

cd "$WORK"  # not the repository: its packages must come from the wheel
export PYTHONPATH=
"$VPY" - "$REPO" <<'EOF'
import sys
from pathlib import Path

import jaxgrid, planner, train
from planner.paper import paper_scenes

repo = Path(sys.argv[1]).resolve()
for pkg in (jaxgrid, planner, train):
    where = Path(pkg.__file__).resolve()
    assert not where.is_relative_to(repo), f"{pkg.__name__} imported from the checkout: {where}"
scenes = paper_scenes()
assert len(scenes) == 15, f"expected the paper's 15 scenes in the wheel, found {len(scenes)}"
print(f"imports from the wheel; {len(scenes)} paper scenes shipped")
EOF

SCENE="$("$VPY" -c 'from planner.paper import DATA_DIR; print(DATA_DIR / "multi_0.txt")')"
echo "jaxgrid-plan --mode symbolic --scene-file $(basename "$SCENE"):"
"$WORK/venv/bin/jaxgrid-plan" --mode symbolic --scene-file "$SCENE"
"$WORK/venv/bin/jaxgrid" demo --out-dir "$WORK/out"
test -s "$WORK/out/scene.png" && test -s "$WORK/out/episode.gif"
for script in jaxgrid-train jaxgrid-imitate jaxgrid-distill jaxgrid-pbt jaxgrid-evaluate; do
  test -x "$WORK/venv/bin/$script" || { echo "console script $script missing"; exit 1; }
done
echo "wheel check passed in $((SECONDS - start)) s"
