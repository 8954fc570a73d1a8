#!/usr/bin/env bash
# Side venv with the REAL LeRobot (lerobot 0.4.4) for interoperability checks of
# affordvla.data.lerobot: `tools/lerobot_interop.py` runs in it; the training venv never imports it.
#
#   bash tools/setup_lerobot_venv.sh            # creates /work/main/.venv-lerobot (or $LEROBOT_VENV)
#
# Idempotent (a stamp file plus an import check; rerunning is a no-op that takes ~7 s) and
# non-interactive. Everything runs offline from the hub's point of view (HF_HUB_OFFLINE=1); pip
# uses the registry / local wheel mirrors configured on the machine.
#
# Recipe (lerobot pins torch<2.11, torchvision<0.26, torchcodec<0.11, huggingface-hub<0.36, ...):
#   - Python 3.11; torch 2.14.1 + torchvision 0.29.1 + torchcodec 1.0.0 with --no-deps, then torch's
#     own requirements except triton (not needed to import torch or decode; saves ~0.9 GB);
#   - lerobot 0.4.4 with --no-deps;
#   - what lerobot.datasets imports at run time, found by trying: datasets<5, huggingface-hub<0.36,
#     av<16 (lerobot's pin; it encodes with PyAV), jsonlines, packaging<26, pyarrow, accelerate<2
#     (lerobot.utils.utils imports it; installed --no-deps, else pip pulls triton back in), plus their
#     dependencies (pandas, fsspec, requests, tqdm, psutil, pyyaml, safetensors ...);
#   - FFmpeg shared libraries from Debian (torchcodec loads the system libavcodec/libavformat/...;
#     it bundles none): `apt-get install --no-install-recommends ffmpeg` when none is found.
#
# Measured here (2 cores, 2026-12): 2 min 7 s from scratch (127 s: pip ~110 s, apt ~12 s for
# FFmpeg), 6.6 s when already set up; size 5.1 GB (du -sh), almost all of it what the torch 2.14.1
# CUDA wheel needs to import (nvidia/ 3.2 GB, torch/ 1.2 GB); lerobot + the dataset stack
# (datasets, pandas, pyarrow, av, ...) ~0.5 GB. Installing triton as well would add 0.9 GB.
# Versions it ends with: lerobot 0.4.4, torch 2.14.1, torchvision 0.29.1, torchcodec 1.0.0,
# datasets 4.8.5, huggingface-hub 0.35.x, av 15.1.0, pyarrow 26.0.1, pandas 3.1.2, accelerate 1.16.0.
#
# Corrections to shared/STACK.md's LeRobot note (found while building this):
#   - torchcodec 1.0.0 needs FFmpeg shared libraries on the system (versions 4-8 supported; Debian
#     bookworm has FFmpeg 5.1 = libavcodec59); the base image has none, so LeRobotDataset fails to
#     decode video ("Could not load libtorchcodec ... libavutil.so.NN: cannot open shared object").
#   - LeRobot's fallback backend "pyav" is unusable beside torchvision 0.29: it calls
#     torchvision.io.VideoReader, which no longer exists (AttributeError), so torchcodec (with the
#     system FFmpeg) is the only working decoder in this venv.
#   - lerobot 0.4.4's dataset code also needs `accelerate` (imported by lerobot.utils.utils).
#   - triton (which torch 2.14.1 requires) can be left out.
#   - lerobot's huggingface-hub<0.36 pin need not be ignored in a side venv: only transformers 5
#     (not needed for datasets) conflicts with it; hub 0.35.3 works offline with local roots.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LEROBOT_VENV:-$ROOT/.venv-lerobot}"
STAMP="$VENV/.lerobot-0.4.4-installed"
. "$ROOT/tools/lib/venv.sh"
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 PIP_DISABLE_PIP_VERSION_CHECK=1 DEBIAN_FRONTEND=noninteractive

have_ffmpeg_libs() {
  ldconfig -p 2>/dev/null | grep -qE 'libavcodec\.so\.(58|59|60|61|62) '
}

check() {
  "$VENV/bin/python" - <<'EOF'
import os
os.environ.setdefault("HF_HUB_OFFLINE", "1")
import torch, torchcodec  # noqa: F401
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401
from torchcodec._internally_replaced_utils import load_core_libraries
load_core_libraries()  # raises unless a supported system FFmpeg is found
EOF
}

if [ -f "$STAMP" ] && have_ffmpeg_libs && check >/dev/null 2>&1; then
  echo "lerobot side venv ready: $VENV"
  exit 0
fi

start=$(date +%s)

if ! have_ffmpeg_libs; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing FFmpeg shared libraries (Debian ffmpeg) for torchcodec"
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends ffmpeg >/dev/null
  else
    echo "torchcodec needs FFmpeg shared libraries (4-8): install Debian's ffmpeg (as root: apt-get install ffmpeg)" >&2
    exit 1
  fi
fi

find_python PYTHON311 3.11 "the lerobot venv (lerobot 0.4.4 is the newest release for 3.11)"
make_venv "$PYTHON311" "$VENV"
PIP=("$VENV/bin/python" -m pip install -q)

# torch & co. without their pins, then torch's own requirements minus triton.
"${PIP[@]}" --no-deps torch==2.14.1 torchvision==0.29.1 torchcodec==1.0.0
"${PIP[@]}" filelock 'typing-extensions>=4.10.0' 'setuptools>=77.0.3,<81' 'sympy>=1.13.3' 'networkx>=2.5.1' \
  jinja2 'fsspec>=0.8.5' numpy pillow \
  'cuda-toolkit[cublas,cudart,cufft,cufile,cupti,curand,cusolver,cusparse,nvjitlink,nvrtc,nvtx]==13.0.3' \
  'cuda-bindings>=13.0.3,<14' nvidia-cudnn-cu13==9.24.0.43 nvidia-cusparselt-cu13==0.8.1 \
  nvidia-nccl-cu13==2.30.7 nvidia-nvshmem-cu13==3.4.5
# lerobot itself without its pins, then what its dataset code imports.
"${PIP[@]}" --no-deps lerobot==0.4.4
"${PIP[@]}" 'datasets>=4.0.0,<5' 'huggingface-hub>=0.34.2,<0.36' 'av>=15,<16' 'jsonlines>=4,<5' \
  'packaging>=24.2,<26' pyarrow psutil pyyaml safetensors
# accelerate without deps: resolving its torch requirement would pull triton back in.
"${PIP[@]}" --no-deps 'accelerate>=1.10,<2'

check
touch "$STAMP"
echo "lerobot side venv ready: $VENV ($(( $(date +%s) - start )) s, $(du -sh "$VENV" | cut -f1))"
