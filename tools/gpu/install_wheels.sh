#!/usr/bin/env bash
# tools/gpu/install_wheels.sh WHEEL_DIR TARGET [MODULE ...]
#
# Installs every wheel of WHEEL_DIR (the .gpu-wheels/ bundle of make gpu-wheels) into the folder
# TARGET, offline (--no-index --no-deps: nothing is fetched and nothing but TARGET is written; the
# interpreter's own site-packages stay as they are), then checks that, with
# PYTHONPATH=TARGET:src, the modules import and that each one comes from TARGET or src/. The lent
# GPU machine runs this before the GPU check, which then runs the project with
# PYTHONPATH=TARGET:src; make compat runs it the same way.
#
# Required modules (MODULE ..., default: hydra omegaconf affordvla): one that does not import
# fails the install (exit 1). Optional modules (OPTIONAL_MODULES, default: deepspeed websockets):
# one that does not import is a warning, listed in TARGET/MISSING_OPTIONAL.txt, exit 0: only the
# ZeRO-2 test and estimate need deepspeed, only the serving section needs websockets, and the GPU
# check skips those with the reason instead of losing every section.
#
# Env: PYTHON (default python3: on the lent machine, the interpreter that holds torch).
# deepspeed picks its accelerator at import (CUDA when torch sees a GPU, else CPU with a warning):
# no DS_ACCELERATOR is set or needed, on a CPU-only machine either; don't set it on the GPU machine.
set -euo pipefail

die() { echo "install_wheels: ERROR: $*" >&2; exit 1; }

[ $# -ge 2 ] || die "usage: $0 WHEEL_DIR TARGET [MODULE ...]"
WHEELS=$1
TARGET=$2
shift 2
MODULES=("$@")
[ ${#MODULES[@]} -gt 0 ] || MODULES=(hydra omegaconf affordvla)
read -r -a OPTIONAL <<< "${OPTIONAL_MODULES-deepspeed websockets}"
PYTHON=${PYTHON:-python3}
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)

[ -d "$WHEELS" ] || die "no wheel folder '$WHEELS' (make gpu-wheels builds .gpu-wheels/; a device call needs it in carry)"
shopt -s nullglob
wheels=("$WHEELS"/*.whl)
shopt -u nullglob
[ ${#wheels[@]} -gt 0 ] || die "no *.whl in '$WHEELS' (make gpu-wheels builds them)"
command -v "$PYTHON" >/dev/null 2>&1 || die "no interpreter '$PYTHON' (set PYTHON=...)"

mkdir -p "$TARGET"
TARGET=$(cd "$TARGET" && pwd)
# --upgrade: replace what an earlier run left in TARGET (pip otherwise keeps it and only warns).
# No pip config file and no PIP_* index/link/constraint settings: only the wheels given are looked at.
env -u PIP_FIND_LINKS -u PIP_INDEX_URL -u PIP_EXTRA_INDEX_URL -u PIP_CONSTRAINT -u PIP_REQUIREMENT \
    -u PIP_TARGET -u PIP_PREFIX -u PIP_USER PIP_CONFIG_FILE=/dev/null \
  "$PYTHON" -m pip install --quiet --disable-pip-version-check --no-index --no-deps --no-cache-dir \
    --no-compile --upgrade --find-links "$WHEELS" --target "$TARGET" "${wheels[@]}" \
  || die "pip install of ${#wheels[@]} wheels from '$WHEELS' into '$TARGET' failed (see above)"

# the check, exactly as the project will be run: PYTHONPATH=TARGET:src
rm -f "$TARGET/MISSING_OPTIONAL.txt"
PYTHONPATH="$TARGET:$ROOT/src" "$PYTHON" - "$TARGET" "$ROOT/src" "${OPTIONAL[*]}" "${MODULES[@]}" <<'PYCHECK' \
  || die "with PYTHONPATH=$TARGET:$ROOT/src, not every module of '${MODULES[*]}' imports from the bundle (see above)"
import importlib, os, sys, traceback
target, src, optional, modules = os.path.realpath(sys.argv[1]), os.path.realpath(sys.argv[2]), sys.argv[3].split(), sys.argv[4:]
bad, missing = [], []
for name in optional:
    try:
        mod = importlib.import_module(name)
        where = os.path.realpath(getattr(mod, "__file__", None) or next(iter(getattr(mod, "__path__", [])), "?"))
        print(f"install_wheels: {name} {getattr(mod, '__version__', '')} from {where} (optional)")
    except Exception as exc:  # noqa: BLE001 - optional: warned about, listed, the install goes on
        missing.append(f"{name}: {type(exc).__name__}: {str(exc)[:200]}")
        print(f"install_wheels: WARNING: optional {name} does not import ({type(exc).__name__}: {exc}); "
              "what needs it is skipped", file=sys.stderr)
if missing:
    with open(os.path.join(target, "MISSING_OPTIONAL.txt"), "w") as fh:
        fh.write("\n".join(missing) + "\n")
for name in modules:
    try:
        mod = importlib.import_module(name)
    except Exception as exc:  # noqa: BLE001 - reported with its cause
        traceback.print_exc(limit=-3)
        bad.append(f"import {name}: {type(exc).__name__}: {exc}")
        continue
    where = os.path.realpath(getattr(mod, "__file__", None) or next(iter(getattr(mod, "__path__", [])), "?"))
    if not (where.startswith(target + os.sep) or where.startswith(src + os.sep)):
        bad.append(f"{name} comes from {where}, not from {target} or {src}")
    else:
        print(f"install_wheels: {name} {getattr(mod, '__version__', '')} from {where}")
for b in bad:
    print("install_wheels:", b, file=sys.stderr)
sys.exit(1 if bad else 0)
PYCHECK
echo "install_wheels: ${#wheels[@]} wheels in $TARGET; run the project with PYTHONPATH=$TARGET:$ROOT/src"
