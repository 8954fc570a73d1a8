"""``affordvla.record``: expert episodes from sim workers -> a LeRobot v3.0 dataset with GT masks that
``data=pick_cube`` loads and trains on; fingerprint reuse / regeneration; config errors before any
worker; failed expert episodes counted and dropped."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from affordvla.data import record as rec
from affordvla.data.lerobot import LeRobotReader
from tests.conftest import require_sim_python


def _need_sim_venv() -> None:
    require_sim_python()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, rec.RecordConfig]:
    """4 real expert episodes (seeds 0-3) in 2 sim workers."""
    _need_sim_venv()
    out = tmp_path_factory.mktemp("record") / "pick_cube"
    cfg = rec.config_from({"task": "pick_cube", "episodes": 4, "workers": 2, "seed": 0, "out": str(out),
                           "progress": False})
    assert rec.record(cfg, log=lambda _m: None) == out.absolute()
    return out, cfg


def test_record_writes_a_valid_lerobot_dataset(recorded):
    out, cfg = recorded
    reader = LeRobotReader(out)
    assert reader.version == "v3.0" and reader.num_episodes == 4 and reader.fps == 10
    assert sorted(reader.camera_keys) == ["observation.images.primary", "observation.images.wrist"]
    assert reader.features["observation.state"]["shape"] == [8] and reader.features["action"]["shape"] == [7]
    assert {reader.task_of(ep.start) for ep in reader.episodes} <= {f"pick up the {c} cube" for c in ("red", "green", "blue")}
    frames = reader.frames("observation.images.primary", [0, reader.num_frames - 1])
    assert frames.shape == (2, 128, 128, 3) and frames.std() > 5
    for view in ("primary", "wrist"):
        col = reader.column(f"affordance_mask.{view}")
        assert len(col) == reader.num_frames and all(col)
        assert col[0] == f"{view}/episode_000000/frame_000000.png"
        from affordvla.segmenters.base import read_mask_png

        nonempty = [read_mask_png(out / "sim_masks" / p, (128, 128)).any() for p in col]
        assert np.mean(nonempty) >= 0.95, f"{view}: only {np.mean(nonempty):.0%} of the frames have a target mask"
    meta = json.loads((out / rec.RECORD_META).read_text())
    assert meta["episodes_requested"] == 4 and meta["episodes_kept"] == 4 and meta["episodes_lost"] == []
    assert meta["seeds"] == [0, 1, 2, 3] and [e["seed"] for e in meta["episodes"]] == [0, 1, 2, 3]
    assert meta["expert_success"]["successes"] == 4
    lo, hi = meta["expert_success"]["wilson95"]
    assert 0.4 < lo < 0.6 and hi == 1.0
    assert meta["fingerprint"] == rec.resolve(cfg).fingerprint and meta["steps_per_s"] > 0
    assert meta["worker_failures"] == []
    affordance = json.loads((out / "meta" / "affordance.json").read_text())
    assert affordance["mask_root"] == "sim_masks" and affordance["segmenter"] == "sim_gt"
    leftovers = [p.name for p in out.parent.iterdir() if p.name != out.name]
    assert leftovers == [], f"staging / temporary folders left beside the dataset: {leftovers}"


def test_recorded_dataset_loads_with_masks_and_trains(recorded, compose, tmp_path):
    from affordvla.data.datamodule import build_datamodule
    from affordvla.training.fit import run

    out, _ = recorded
    cfg = compose("data=pick_cube", f"data.sources.0.root={out}", "data.val_fraction=0.25",
                  "trainer.max_steps=2", "trainer.val_check_interval=2", "logger=none")
    assert list(cfg.data.modality.cameras) == ["observation.images.primary", "observation.images.wrist"]
    dm = build_datamodule(cfg.data, cfg.action_head)
    dm.check_data()
    train, val = dm._datasets()
    assert len(train[0]) > 0 and len(val[0]) > 0
    sample = train[0][len(train[0]) // 2]
    for key in ("masks", "external_masks"):
        assert sample[key].shape == (2, 64, 64)
        assert bool(sample["mask_valid"].all()) and all(float(sample[key][v].sum()) > 0 for v in range(2)), key
    result = run(cfg, tmp_path)
    assert np.isfinite(result["metrics"]["train/loss_act"]) and np.isfinite(result["metrics"]["train/loss_aff"])
    assert 0.0 <= result["metrics"]["val/mask_iou"] <= 1.0


def test_ensure_dataset_reuses_a_matching_fingerprint(recorded, monkeypatch):
    out, cfg = recorded
    before = (out / "meta" / "info.json").stat().st_mtime_ns
    monkeypatch.setattr(rec, "record", lambda *a, **k: pytest.fail("a matching dataset was recorded again"))
    lines: list[str] = []
    assert rec.ensure_dataset(cfg, log=lines.append) == out.absolute()
    assert len(lines) == 1 and "reusing" in lines[0]
    assert (out / "meta" / "info.json").stat().st_mtime_ns == before
    assert rec.main([f"out={out}", "episodes=4", "workers=1", "progress=false"]) == 0  # workers: not in the fingerprint


def test_runs_needing_one_recording_take_turns_and_the_second_reuses_it(tmp_path, monkeypatch):
    """Two ensure_dataset calls at once on one folder (ablate parallel=2): one records, the other
    waits on the recording lock, then reuses the recording; nothing is left beside the dataset."""
    out = tmp_path / "data" / "pick_cube"
    cfg = rec.config_from({"out": str(out), "episodes": 2, "workers": 1, "progress": False})
    recorded: list[str] = []

    def fake_record(r, log):  # the real one needs the sim venv; this one only takes its time
        recorded.append(threading.current_thread().name)
        time.sleep(0.5)
        (r.out / "meta").mkdir(parents=True)
        (r.out / "meta" / "info.json").write_text("{}")
        (r.out / rec.RECORD_META).write_text(json.dumps({"fingerprint": r.fingerprint, "episodes_kept": 2,
                                                          "expert_success": {"rate": 1.0}}))
        return r.out

    monkeypatch.setattr(rec, "record", fake_record)
    logs: dict[str, list[str]] = {"a": [], "b": []}
    got: dict[str, Path] = {}

    def call(name: str) -> None:
        got[name] = rec.ensure_dataset(cfg, log=logs[name].append)

    first = threading.Thread(target=call, args=("a",), name="a")
    first.start()
    while not recorded:
        time.sleep(0.01)
    second = threading.Thread(target=call, args=("b",), name="b")
    second.start()
    first.join(10), second.join(10)
    assert recorded == ["a"] and got == {"a": out.absolute(), "b": out.absolute()}
    assert "waiting for it" in logs["b"][0] and "reusing" in logs["b"][-1], logs["b"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["pick_cube"]
    assert rec.lock_path(out).is_file() and rec.lock_path(out) != rec.lock_path(tmp_path / "other")


def test_ensure_dataset_regenerates_a_mismatch_and_drops_failed_episodes(recorded, tmp_path):
    """seed 2 needs 24 steps, seed 3 20: with spec.horizon=22 episode 0 (seed 2) fails and is dropped."""
    out, _ = recorded
    copy = tmp_path / "pick_cube"
    shutil.copytree(out, copy)
    cfg = rec.config_from({"out": str(copy), "episodes": 2, "seed": 2, "workers": 2, "spec.horizon": 22,
                           "progress": False})
    lines: list[str] = []
    assert rec.ensure_dataset(cfg, log=lines.append) == copy.absolute()
    assert "regenerating" in lines[0] and "episodes: 4 -> 2" in lines[0] and "spec.horizon: 80 -> 22" in lines[0]
    meta = json.loads((copy / rec.RECORD_META).read_text())
    assert meta["episodes_finished"] == 2 and meta["episodes_failed"] == 1 and meta["episodes_dropped"] == 1
    assert meta["failed_ids"] == [0] and meta["episodes_kept"] == 1 and meta["expert_success"]["successes"] == 1
    assert [e["seed"] for e in meta["episodes"]] == [3]
    assert any("1 failed episode dropped" in line for line in lines)
    assert LeRobotReader(copy).num_episodes == 1


@pytest.mark.parametrize("args, message", [
    (["spec.bogus=1"], "unknown spec keys ['bogus']; known keys"),
    (["spec.num_objects=two"], "spec.num_objects='two': expected an integer"),
    (["spec.colours=[red,pink,blue]"], "unknown colours ['pink']"),
    (["episodes=0"], "episodes=0"),
    (["colour=red"], "unknown key 'colour'; valid keys: task, suite, tasks, episodes"),
    (["task=stack_cubes"], "unknown task 'stack_cubes'; valid tasks: libero, pick_cube"),
    (["fps=30"], "fps must equal"),
    (["codec=mpeg2"], "codec='mpeg2'"),
])
def test_config_errors_exit_2_before_any_worker(args, message, tmp_path, monkeypatch, capsys):
    import affordvla.simulation.workers

    monkeypatch.setattr(affordvla.simulation.workers, "WorkerPool", lambda *a, **k: pytest.fail("a worker pool was started"))
    assert rec.main([f"out={tmp_path / 'ds'}", *args]) == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_existing_folder_of_other_data_is_never_replaced(tmp_path, monkeypatch, capsys):
    import affordvla.simulation.workers

    monkeypatch.setattr(affordvla.simulation.workers, "WorkerPool", lambda *a, **k: pytest.fail("a worker pool was started"))
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "notes.txt").write_text("mine")
    assert rec.main([f"out={tmp_path / 'ds'}", "overwrite=true"]) == 2
    assert "not a dataset recorded by affordvla.record" in capsys.readouterr().err
    assert (tmp_path / "ds" / "notes.txt").read_text() == "mine"


def _fake_workers(successes: list[bool]):
    """Stands in for the sim workers: writes result JSON + npz files as a worker does."""
    def run(r, staging, log):
        (staging / "episodes").mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(0)
        results = {}
        for i, ok in enumerate(successes):
            T = 5 + i
            arrays = {"state": rng.normal(size=(T, 8)).astype(np.float32),
                      "action": rng.uniform(-1, 1, size=(T, 7)).astype(np.float32)}
            for v in r.views:
                arrays[f"image.{v}"] = rng.integers(0, 255, size=(T, 32, 32, 3), dtype=np.uint8)
                m = np.zeros((T, 32, 32), bool)
                m[:, 4 + i:12 + i, 8:16] = True
                arrays[f"mask.{v}"] = m
            np.savez(staging / "episodes" / f"{i:06d}.npz", **arrays)
            results[i] = {"id": i, "seed": r.cfg.seed + i, "success": ok, "steps": T, "arrays": f"{i:06d}.npz",
                          "instruction": "pick up the red cube", "task": "pick_cube"}
            (staging / "episodes" / f"{i:06d}.json").write_text(json.dumps(results[i]))
        return results, [], 1.0
    return run


@pytest.mark.parametrize("keep_failed", [False, True])
def test_failed_episodes_are_counted_and_dropped_unless_kept(keep_failed, tmp_path, monkeypatch):
    monkeypatch.setattr(rec, "_run_workers", _fake_workers([True, False, True, False, True]))
    out = tmp_path / "ds"
    lines: list[str] = []
    rec.record(rec.config_from({"out": str(out), "episodes": 5, "keep_failed": keep_failed, "codec": "h264",
                                "progress": False}), log=lines.append)
    meta = json.loads((out / rec.RECORD_META).read_text())
    assert meta["episodes_failed"] == 2 and meta["failed_ids"] == [1, 3]
    assert meta["episodes_kept"] == (5 if keep_failed else 3)
    assert meta["episodes_dropped"] == (0 if keep_failed else 2)
    assert meta["expert_success"]["successes"] == 3 and meta["expert_success"]["episodes"] == 5
    assert any("expert success 3/5 = 60.0%" in line and "2 failed episodes" in line for line in lines)
    assert any("WARNING" in line for line in lines)  # under 90%
    reader = LeRobotReader(out)
    kept_ids = [0, 1, 2, 3, 4] if keep_failed else [0, 2, 4]
    assert reader.num_episodes == len(kept_ids)
    assert [e.length for e in sorted(reader.episodes, key=lambda e: e.index)] == [5 + i for i in kept_ids]  # id order
    assert [e["sim_id"] for e in meta["episodes"]] == kept_ids
    col = reader.column("affordance_mask.primary")
    assert col[0] == "primary/episode_000000/frame_000000.png" and (out / "sim_masks" / col[-1]).is_file()
    assert not list(tmp_path.glob(".ds.*")), "staging or temporary folder left behind"


def test_wilson_interval():
    lo, hi = rec.wilson_interval(9, 10)
    assert lo == pytest.approx(0.5958, abs=1e-3) and hi == pytest.approx(0.9821, abs=1e-3)
    assert rec.wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = rec.wilson_interval(50, 50)
    assert hi == 1.0 and lo == pytest.approx(0.9287, abs=1e-3)


@pytest.mark.slow
def test_recorded_dataset_loads_in_real_lerobot(recorded, tmp_path):
    """LeRobot 0.4.4's own LeRobotDataset (side venv, `make lerobot-venv`) reads the recording:
    the same frames, actions and mask columns as our reader."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    side = root / ".venv-lerobot" / "bin" / "python"
    if not side.exists():
        pytest.skip("no LeRobot side venv (make lerobot-venv)")
    out, _ = recorded
    dump = tmp_path / "dump.npz"
    subprocess.run([str(side), str(root / "tools" / "lerobot_interop.py"), "dump", str(out), str(dump)],
                   check=True, timeout=600, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    got = np.load(dump)
    reader = LeRobotReader(out)
    for view in ("primary", "wrist"):
        assert list(got[f"affordance_mask.{view}"]) == list(reader.column(f"affordance_mask.{view}"))
    for key in reader.camera_keys:
        assert np.array_equal(got[key], reader.frames(key, range(reader.num_frames)))
    assert np.array_equal(got["action"], reader.column("action"))
