#!/usr/bin/env bash
# The ManiSkill3 venv: mani-skill 3.0.1 + SAPIEN 3.0.3 (+ the CPU torch wheel, msgpack,
# websockets) for the affordvla_sim workers of the SimplerEnv WidowX/Bridge tasks
# (affordvla_sim.tasks.maniskill: simpler_bridge, maniskill_pickcube).
#
#   bash tools/setup_maniskill_venv.sh      # creates <repo>/.venv-maniskill (or $MANISKILL_VENV)
#
# Non-interactive and idempotent: the stamp $VENV/.maniskill-installed holds the sha256 of
# requirements/maniskill.txt; while it matches and lavapipe is in place, a rerun only rewrites the
# .pth file and checks the imports (a few seconds). A changed requirements file reinstalls.
#
# Steps:
#   1. SAPIEN renders on the CPU only through Mesa's lavapipe Vulkan driver from Mesa >= 25
#      (bookworm's 22.3 fails; shared/STACK.md "Simulation"). On Debian bookworm, as root, it
#      adds the bookworm-backports source (/etc/apt/sources.list.d/bookworm-backports.sources,
#      only if no source names bookworm-backports yet) and installs mesa-vulkan-drivers from it
#      (apt also lifts libgl1-mesa-dri / libegl-mesa0 / libglx-mesa0 / libgbm1 to the same Mesa;
#      MuJoCo's EGL rendering in .venv-sim was checked to work on it). Other Debian releases get
#      mesa-vulkan-drivers from their own suites. Not root: it says what to install and stops.
#   2. The venv (Python 3.11) with requirements/maniskill.txt (pip's configured indexes; the torch
#      CPU wheel comes from the local wheel folder /opt/wheels).
#   3. affordvla_src.pth in its site-packages, pointing at <repo>/src.
#   4. A self-check: imports, builds the asset-free task maniskill_pickcube (PickCube-v1, Panda
#      with a wrist camera), renders both cameras on the CPU, checks the frames are not blank,
#      steps it and reports steps/s; it fails if transformers/lightning/affordvla got imported.
#
# The SimplerEnv Bridge tasks also need ManiSkill's Bridge assets, a hub download this machine
# cannot make: on a networked machine `python -m mani_skill.utils.download_asset bridge_v2_real2sim -y`
# and `... widowx250s -y` (the task's error message names the exact line and folder).
#
# Measured here (2 cores, shared with other jobs): from scratch 100 s with pip's cache warm (load ~1.5)
# and 224 s on a first run (load ~4.5); the apt step adds ~7 s (update + install) where lavapipe is
# missing; pip alone, cold from the registry, ~90 s. The self-check takes ~15-25 s, ~10 s of it
# lavapipe compiling SAPIEN's shaders for the first frame (every new process pays it). A rerun when
# set up: ~4 s. Size 2.2 GB (torch 0.75 GB, mani_skill 0.23 GB, opencv 0.29 GB).
# Self-check numbers: PickCube-v1 ~150-175 steps/s stepped without rendering, ~4-5.5 steps/s
# rendering both 128x128 cameras every step (~95 ms a camera frame on lavapipe, 1 thread).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${MANISKILL_VENV:-$ROOT/.venv-maniskill}"
REQ="$ROOT/requirements/maniskill.txt"
STAMP="$VENV/.maniskill-installed"
MIN_MESA=25
export PIP_DISABLE_PIP_VERSION_CHECK=1 DEBIAN_FRONTEND=noninteractive
unset PYTHONPATH VIRTUAL_ENV
. "$ROOT/tools/lib/venv.sh"

want="$(sha256sum "$REQ" | cut -d' ' -f1)"

write_pth() {
  local site
  site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
  printf '%s\n' "$ROOT/src" > "$site/affordvla_src.pth"
}

mesa_vulkan_major() {  # installed mesa-vulkan-drivers' major version, or 0
  local v
  v="$(dpkg-query -W -f='${Status} ${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
  case "$v" in
    "install ok installed "*) v="${v#install ok installed }"; v="${v#*:}"; echo "${v%%.*}" ;;
    *) echo 0 ;;
  esac
}

have_lavapipe() {
  [ "$(mesa_vulkan_major)" -ge "$MIN_MESA" ] && ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1
}

install_lavapipe() {
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "SAPIEN needs Mesa >= $MIN_MESA's lavapipe to render on the CPU: as root, install" >&2
    echo "mesa-vulkan-drivers from bookworm-backports (apt-get install -t bookworm-backports mesa-vulkan-drivers)" >&2
    exit 1
  fi
  local codename suite=""
  codename="$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")"
  if [ "$codename" = bookworm ]; then
    suite=bookworm-backports
    if ! grep -rqs --include='*.list' --include='*.sources' 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "adding the bookworm-backports apt source (Mesa $MIN_MESA's lavapipe for SAPIEN)"
      cat > /etc/apt/sources.list.d/bookworm-backports.sources <<'EOF'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    fi
  fi
  echo "installing mesa-vulkan-drivers${suite:+ from $suite} (lavapipe)"
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends ${suite:+-t "$suite"} mesa-vulkan-drivers libvulkan1 >/dev/null
  if ! have_lavapipe; then
    echo "mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null) is older than" \
         "$MIN_MESA or has no lavapipe ICD: SAPIEN cannot render on the CPU with it" >&2
    exit 1
  fi
}

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] && [ -x "$VENV/bin/python" ] && have_lavapipe; then
  write_pth
  if "$VENV/bin/python" -c 'import mani_skill, sapien, affordvla_sim.tasks.maniskill, affordvla_client' 2>/dev/null; then
    echo "maniskill venv ready: $VENV"
    exit 0
  fi
fi

start=$(date +%s)
have_lavapipe || install_lavapipe

find_python MANISKILL_PYTHON_BASE 3.11 "the maniskill venv (requirements/maniskill.txt is pinned for it)"

rm -f "$STAMP"
make_venv "$MANISKILL_PYTHON_BASE" "$VENV"
"$VENV/bin/python" -m pip install -q -r "$REQ" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
write_pth

echo "maniskill venv: self-check (imports, PickCube-v1 built, rendered on the CPU and stepped)"
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
if ! OMP_NUM_THREADS=1 "$VENV/bin/python" - 2>"$log" <<'EOF'
import sys
import time

import numpy as np

import affordvla_client  # noqa: F401
import affordvla_sim.worker  # noqa: F401
from affordvla_sim.tasks import make_spec, make_task

t0 = time.perf_counter()
task = make_task("maniskill_pickcube", make_spec("maniskill_pickcube"))
build_s = time.perf_counter() - t0
try:
    task.reset(0)
    frames = task.render()
    state = task.state()
    t1 = time.perf_counter()
    n = 20
    for i in range(n):
        task.step(np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, -1.0]))
    physics = n / (time.perf_counter() - t1)
    t2 = time.perf_counter()
    for i in range(5):
        task.step(np.zeros(7))
        after = task.render()
    rendered = 5 / (time.perf_counter() - t2)
    moved = float(np.abs(task.state()[:3] - state[:3]).max())
finally:
    task.close()
for view, img in {**frames, **{f"{k} (after)": v for k, v in after.items()}}.items():
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 1.0, f"{view}: blank frame {img.shape}"
assert state.shape == (8,) and np.isfinite(state).all(), state
assert moved > 0.01, f"the end effector did not move ({moved:.4f} m) under 25 delta-pose steps"
leaked = [m for m in ("transformers", "lightning", "affordvla") if m in sys.modules]
assert not leaked, f"the sim packages imported the training stack: {leaked}"
import mani_skill, sapien, torch

print(f"mani-skill {mani_skill.__version__} | sapien {sapien.__version__} | torch {torch.__version__} | "
      f"PickCube-v1 built in {build_s:.1f}s | frames {', '.join(f'{v} {i.shape[0]}x{i.shape[1]}' for v, i in frames.items())} | "
      f"{physics:.0f} steps/s unrendered, {rendered:.1f} steps/s rendering both cameras every step")
EOF
then
  cat "$log" >&2
  echo "maniskill venv self-check failed; the stamp was not written" >&2
  exit 1
fi

printf '%s\n' "$want" > "$STAMP"
echo "maniskill venv ready: $VENV ($(( $(date +%s) - start )) s, $(du -sh "$VENV" | cut -f1))"
