#!/usr/bin/env bash
# Regenerate the committed LeRobot fixtures under tests/fixtures/lerobot/ (needs the side venv:
# bash tools/setup_lerobot_venv.sh). All of it takes ~25 s here.
#   v30_lerobot/            written by the real LeRobot (LeRobotDataset.create + add_frame + save_episode + finalize)
#   v30_lerobot_frames.npz  LeRobotDataset's own decoded frames / columns of it
#   v30_libero_layout/      written by the real LeRobot in the hub's LeRobot LIBERO layout (write --layout libero)
#   v21/ + v21_frames.npz   hand-laid v2.1 (tools/make_v21_fixture.py); frames decoded by LeRobot after
#                           LeRobot's own v2.1 -> v3.0 conversion
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="$ROOT/tests/fixtures/lerobot"
SIDE="${LEROBOT_VENV:-$ROOT/.venv-lerobot}/bin/python"
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 SVT_LOG=1
mkdir -p "$OUT"
rm -rf "$OUT/v30_lerobot"
"$SIDE" "$ROOT/tools/lerobot_interop.py" write "$OUT/v30_lerobot"
"$SIDE" "$ROOT/tools/lerobot_interop.py" dump "$OUT/v30_lerobot" "$OUT/v30_lerobot_frames.npz"
rm -rf "$OUT/v30_libero_layout"
"$SIDE" "$ROOT/tools/lerobot_interop.py" write "$OUT/v30_libero_layout" --layout libero
"$ROOT/.venv/bin/python" "$ROOT/tools/make_v21_fixture.py" "$OUT"
find "$OUT" -type f -exec chmod 644 {} +
du -sh "$OUT"
