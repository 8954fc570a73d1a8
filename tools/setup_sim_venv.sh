#!/usr/bin/env bash
# The sim venv: robosuite 1.5.2 + MuJoCo 3.3.7 (+ msgpack, websockets) for the affordvla_sim
# workers, which never import the training stack (torch, transformers, affordvla).
#
#   bash tools/setup_sim_venv.sh        # creates <repo>/.venv-sim (or $SIM_VENV); `make sim-venv`
#
# Non-interactive and idempotent: the stamp file $VENV/.sim-installed holds the sha256 of
# requirements/sim.txt; while it matches, a rerun only rewrites the .pth file and checks that the
# sim packages import (well under a second). A changed requirements/sim.txt reinstalls.
# After installing it
#   - writes affordvla_src.pth into the venv's site-packages, pointing at <repo>/src, so
#     `import affordvla_sim, affordvla_client` works from any directory;
#   - imports robosuite, mujoco, affordvla_sim.worker and affordvla_client, and renders one frame
#     (both cameras) and the target mask of the built-in task pick_cube headless (MUJOCO_GL=egl,
#     Mesa's llvmpipe), failing if the frame is blank, the mask empty, or torch/affordvla got imported.
# Headless rendering needs Mesa's EGL/GL libraries (Debian: libegl1 libgl1 libegl-mesa0
# libgl1-mesa-dri libgbm1); they are installed with apt-get when missing and we are root.
#
# Measured here (2 cores): ~50 s from scratch (pip from the local wheel mirror), <1 s when set up.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${SIM_VENV:-$ROOT/.venv-sim}"
REQ="$ROOT/requirements/sim.txt"
STAMP="$VENV/.sim-installed"
export PIP_DISABLE_PIP_VERSION_CHECK=1 DEBIAN_FRONTEND=noninteractive
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-$MUJOCO_GL}"
unset PYTHONPATH VIRTUAL_ENV
. "$ROOT/tools/lib/venv.sh"

want="$(sha256sum "$REQ" | cut -d' ' -f1)"

write_pth() {
  local site
  site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  printf '%s\n' "$ROOT/src" > "$site/affordvla_src.pth"
}

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] && [ -x "$VENV/bin/python" ]; then
  write_pth
  if "$VENV/bin/python" -c 'import affordvla_sim.tasks, affordvla_client' 2>/dev/null; then
    echo "sim venv ready: $VENV"
    exit 0
  fi
fi

start=$(date +%s)

need_shared_lib 'libEGL\.so\.1 ' "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgbm1" "headless MuJoCo rendering (Mesa EGL)"
find_python SIM_PYTHON_BASE 3.9+ "the sim venv"

rm -f "$STAMP"
make_venv "$SIM_PYTHON_BASE" "$VENV"
"$VENV/bin/python" -m pip install -q -r "$REQ"
write_pth

echo "sim venv: smoke check (imports + one headless frame of pick_cube)"
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
if ! "$VENV/bin/python" - 2>"$log" <<'EOF'
import sys

import mujoco
import robosuite

import affordvla_client  # noqa: F401
import affordvla_sim.worker  # noqa: F401
from affordvla_sim.tasks import make_spec, make_task

task = make_task("pick_cube", make_spec("pick_cube"))
try:
    task.reset(0)
    frames, masks = task.render(), task.target_masks()
finally:
    task.close()
for view, img in frames.items():
    assert img.dtype.name == "uint8" and img.shape[2] == 3 and img.std() > 1.0, f"{view}: blank frame {img.shape}"
assert masks["primary"].any(), "the target's mask is empty in the primary view"
leaked = [m for m in ("torch", "transformers", "lightning", "affordvla") if m in sys.modules]
assert not leaked, f"the sim packages imported the training stack: {leaked}"
print(f"robosuite {robosuite.__version__} | mujoco {mujoco.__version__} | "
      f"frames {', '.join(f'{v} {i.shape[0]}x{i.shape[1]}' for v, i in frames.items())} | "
      f"target mask {int(masks['primary'].sum())} px (primary)")
EOF
then
  cat "$log" >&2  # robosuite's start-up warnings are noise unless the check failed
  echo "sim venv smoke check failed (MUJOCO_GL=$MUJOCO_GL); the stamp was not written" >&2
  exit 1
fi

printf '%s\n' "$want" > "$STAMP"
echo "sim venv ready: $VENV ($(( $(date +%s) - start )) s, $(du -sh "$VENV" | cut -f1))"
