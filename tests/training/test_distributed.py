"""Distributed training paths on CPU."""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]  # tests/


def test_two_stage_schedule_under_two_process_ddp(tmp_path):
    """Stage 1 freezes the VLM, action head and W_aff after DDP has wrapped the model; DDP must
    accept the unused (frozen) parameters, and both ranks must reach the last step."""
    proc = subprocess.run([sys.executable, str(HERE / "scripts" / "ddp_two_stage.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=600, cwd=HERE.parent)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "DDP OK rank 0 step 4" in proc.stdout and "DDP OK rank 1 step 4" in proc.stdout, proc.stdout
