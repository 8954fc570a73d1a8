"""affordvla.utils.io: every atomic write leaves the old content or the new, and no temporary behind."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from affordvla.utils.io import (
    atomic_folder,
    atomic_merge,
    atomic_open,
    atomic_path,
    atomic_torch_save,
    atomic_write_bytes,
    atomic_write_text,
    commit_temp,
    folder_temp,
    staged_temp,
    swap_folder,
    temp_beside,
)


class Killed(Exception):
    """Raised in the middle of a write."""


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _plain_open_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_bytes_and_text_replace_the_file_with_normal_permissions(tmp_path):
    path = tmp_path / "sub" / "dir" / "a.bin"  # missing parents are created
    atomic_write_bytes(path, b"\x00\x01old")
    atomic_write_bytes(path, b"\x00\x01new")
    assert path.read_bytes() == b"\x00\x01new" and _mode(path) == _plain_open_mode()
    text = tmp_path / "t.md"
    atomic_write_text(text, "grüße ✓\n", fsync=False, fsync_dir=True)
    assert text.read_bytes() == "grüße ✓\n".encode("utf-8")
    atomic_write_text(text, "explicit", mode=0o640)
    assert text.read_text() == "explicit" and _mode(text) == 0o640
    assert _names(path.parent) == ["a.bin"] and _names(tmp_path) == ["sub", "t.md"]


def test_a_write_killed_midway_keeps_the_old_content_and_no_temporary(tmp_path):
    path = tmp_path / "results.json"
    atomic_write_text(path, '{"old": 1}')
    seen = []
    with pytest.raises(Killed), atomic_open(path) as fh:
        fh.write(b'{"new": ')
        fh.flush()
        seen = [p for p in _names(tmp_path) if p != "results.json"]
        raise Killed
    assert len(seen) == 1 and seen[0].startswith(".results.json.") and seen[0].endswith(".tmp")
    assert path.read_text() == '{"old": 1}'
    assert _names(tmp_path) == ["results.json"]


def test_a_write_killed_before_the_target_exists_leaves_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt), atomic_open(tmp_path / "new.bin") as fh:
        fh.write(b"x" * 100_000)
        raise KeyboardInterrupt
    assert _names(tmp_path) == []


class _Unpicklable:
    def __reduce__(self):
        raise Killed("cannot pickle")


def test_torch_save_round_trips_and_a_failed_save_keeps_the_previous_file(tmp_path):
    path = tmp_path / "last.ckpt"
    atomic_torch_save({"step": 1, "w": torch.ones(3)}, path, fsync_dir=True, mode=0o600)
    assert _mode(path) == 0o600
    # torch.save has already written the start of the archive when pickling fails
    with pytest.raises(Killed):
        atomic_torch_save({"step": 2, "w": torch.zeros(1000), "bad": _Unpicklable()}, path, mode=0o600)
    got = torch.load(path, weights_only=True)
    assert got["step"] == 1 and torch.equal(got["w"], torch.ones(3))
    assert _names(tmp_path) == ["last.ckpt"]


def test_torch_save_gives_normal_permissions_by_default(tmp_path):
    atomic_torch_save([torch.arange(4)], tmp_path / "x.pt")
    assert _mode(tmp_path / "x.pt") == _plain_open_mode()
    assert torch.equal(torch.load(tmp_path / "x.pt", weights_only=True)[0], torch.arange(4))


def test_atomic_path_serves_writers_that_take_a_file_name(tmp_path):
    path = tmp_path / "out.ckpt"
    with atomic_path(path, fsync=False) as tmp:
        assert tmp.parent == tmp_path and tmp.exists() and not path.exists()
        torch.save({"a": torch.ones(2)}, str(tmp))  # opens the name itself, as converters do
    assert torch.load(path, weights_only=True)["a"].shape == (2,)
    assert _mode(path) == _plain_open_mode()
    with pytest.raises(Killed), atomic_path(path) as tmp:
        tmp.write_bytes(b"half")
        raise Killed
    assert torch.load(path, weights_only=True)["a"].shape == (2,)
    assert _names(tmp_path) == ["out.ckpt"]


def test_staged_temp_waits_for_commit_and_is_removed_on_error(tmp_path):
    path = tmp_path / "file-000.parquet"
    path.write_bytes(b"original")
    with staged_temp(path) as tmp:
        tmp.write_bytes(b"staged")
    assert tmp.read_bytes() == b"staged" and path.read_bytes() == b"original"  # not renamed yet
    commit_temp(tmp, path, fsync=False)
    assert path.read_bytes() == b"staged" and _names(tmp_path) == ["file-000.parquet"]
    with pytest.raises(Killed), staged_temp(path) as tmp:
        tmp.write_bytes(b"partial")
        raise Killed
    assert not tmp.exists() and _names(tmp_path) == ["file-000.parquet"]


def test_temp_beside_names_are_fresh_hidden_and_in_the_same_folder(tmp_path):
    a, b = temp_beside(tmp_path / "v" / "file.mp4"), temp_beside(tmp_path / "v" / "file.mp4")
    assert a != b and a.parent == b.parent == tmp_path / "v"
    assert a.name.startswith(".file.mp4.") and a.name.endswith(".tmp") and a.stat().st_size == 0
    assert _mode(a) == _plain_open_mode()
    commit_temp(a, tmp_path / "v" / "file.mp4", fsync=True, fsync_dir=True)
    assert _names(tmp_path / "v") == [b.name, "file.mp4"]


def test_a_killed_checkpoint_write_leaves_a_name_the_resume_cleanup_removes(tmp_path):
    from affordvla.training.resume import remove_stale_checkpoint_temps

    (tmp_path / "last.ckpt").write_bytes(b"keep")
    left = temp_beside(tmp_path / "last.ckpt", mode=0o600)  # what a kill during atomic_torch_save leaves
    left.write_bytes(b"partial")
    assert remove_stale_checkpoint_temps(tmp_path) == [(left, 7)]
    assert _names(tmp_path) == ["last.ckpt"]


def _fill(folder: Path, text: str) -> None:
    (folder / "model.safetensors").write_text(text)
    (folder / "deep").mkdir()
    (folder / "deep" / "meta.json").write_text(text)


def test_folder_is_written_aside_then_renamed_and_replaces_an_earlier_one(tmp_path):
    out = tmp_path / "policy"
    with atomic_folder(out) as tmp:
        assert tmp == tmp_path / ".policy.tmp" and tmp.is_dir() and not out.exists()
        _fill(tmp, "v1")
    assert (out / "deep" / "meta.json").read_text() == "v1"
    (out / "stale-extra").write_text("gone after the replace")
    with atomic_folder(out, replace=True) as tmp:
        _fill(tmp, "v2")
    assert sorted(p.name for p in out.rglob("*")) == ["deep", "meta.json", "model.safetensors"]
    assert (out / "model.safetensors").read_text() == "v2" and _names(tmp_path) == ["policy"]


def test_folder_killed_midway_keeps_the_old_folder_and_no_temporary(tmp_path):
    out = tmp_path / "policy"
    with atomic_folder(out) as tmp:
        _fill(tmp, "old")
    with pytest.raises(Killed), atomic_folder(out) as tmp:
        (tmp / "model.safetensors").write_text("half")
        raise Killed
    assert (out / "model.safetensors").read_text() == "old" and _names(tmp_path) == ["policy"]


def test_folder_without_replace_refuses_an_existing_target(tmp_path):
    out = tmp_path / "policy"
    out.mkdir()
    (out / "mine").write_text("untouched")
    with pytest.raises(FileExistsError), atomic_folder(out, replace=False) as tmp:
        _fill(tmp, "new")
    assert _names(out) == ["mine"] and _names(tmp_path) == ["policy"]


def test_folder_clears_the_temporary_left_by_a_killed_write(tmp_path):
    leftover = tmp_path / ".policy.tmp"
    (leftover / "deep").mkdir(parents=True)
    (leftover / "deep" / "junk").write_text("from a killed export")
    with atomic_folder(tmp_path / "policy") as tmp:
        assert _names(tmp) == []
        (tmp / "model.safetensors").write_text("fresh")
    assert _names(tmp_path / "policy") == ["model.safetensors"] and _names(tmp_path) == ["policy"]


def test_a_suffix_keeps_the_extension_for_writers_that_choose_the_format_from_it(tmp_path):
    from PIL import Image

    path = tmp_path / "masks.png"
    img = Image.new("RGB", (4, 3), (255, 0, 0))
    with pytest.raises(ValueError):  # PIL cannot tell the format of a plain ``.tmp`` name
        with atomic_path(path, fsync=False) as tmp:
            img.save(tmp)
    with atomic_path(path, fsync=False, suffix=".png") as tmp:
        assert tmp.name.startswith(".masks.png.") and tmp.name.endswith(".tmp.png")
        img.save(tmp)
    with Image.open(path) as back:
        assert back.format == "PNG" and back.size == (4, 3)
    with pytest.raises(Killed), staged_temp(path, suffix=".png") as tmp:
        raise Killed
    assert _names(tmp_path) == ["masks.png"] and _mode(path) == _plain_open_mode()


def test_swap_folder_keeps_the_old_folder_aside_until_the_new_one_is_in_place(tmp_path):
    out, new = tmp_path / "ds", tmp_path / "new"
    out.mkdir()
    (out / "v").write_text("old")
    with pytest.raises(FileNotFoundError):  # the rename of ``new`` fails: the old folder is put back
        swap_folder(tmp_path / "missing", out)
    assert (out / "v").read_text() == "old" and _names(tmp_path) == ["ds"]
    new.mkdir()
    (new / "v").write_text("new")
    swap_folder(new, out)
    assert (out / "v").read_text() == "new" and _names(tmp_path) == ["ds"]
    # a crash between the two renames left only ``.ds.old``: it survives until the new folder is in place
    out.rename(tmp_path / ".ds.old")
    new.mkdir()
    (new / "v").write_text("newer")
    swap_folder(new, out)
    assert (out / "v").read_text() == "newer" and _names(tmp_path) == ["ds"]
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    new.mkdir()
    swap_folder(new, out, aside=scratch / "previous")
    assert _names(out) == [] and _names(scratch) == [] and _names(tmp_path) == ["ds", "scratch"]


def test_unique_folder_writers_do_not_collide_and_the_old_folder_stays_readable(tmp_path):
    out = tmp_path / "dataset"
    with atomic_folder(out, unique=True) as first:
        _fill(first, "v1")
    with atomic_folder(out, unique=True) as a, atomic_folder(out, unique=True) as b:
        assert a != b and a.name == b.name == "dataset" and a.is_dir() and _names(a) == []
        assert a.parent.parent == tmp_path and a.parent.name.startswith(".dataset.") and a.parent.name.endswith(".tmp")
        _fill(a, "a")
        _fill(b, "b")
        assert (out / "model.safetensors").read_text() == "v1"  # mid-write, readers see the old folder
    assert (out / "model.safetensors").read_text() == "a" and _names(tmp_path) == ["dataset"]  # last to finish wins
    with pytest.raises(Killed), atomic_folder(out, unique=True) as tmp:
        (tmp / "half").write_text("x")
        raise Killed
    assert (out / "deep" / "meta.json").read_text() == "a" and _names(tmp_path) == ["dataset"]


def test_atomic_merge_replaces_the_written_files_and_keeps_the_others(tmp_path):
    model = tmp_path / "clipseg"
    with atomic_merge(model) as tmp:  # the folder is created
        assert tmp.parent == model and tmp.name.startswith(".save.")
        _fill(tmp, "v1")
        (tmp / "tokenizer.json").write_text("tok")
    with atomic_merge(model) as tmp:
        _fill(tmp, "v2")
    assert _names(model) == ["deep", "model.safetensors", "tokenizer.json"]
    assert (model / "deep" / "meta.json").read_text() == "v2" and (model / "tokenizer.json").read_text() == "tok"
    with pytest.raises(Killed), atomic_merge(model) as tmp:
        (tmp / "model.safetensors").write_text("half")
        raise Killed
    assert (model / "model.safetensors").read_text() == "v2" and _names(model) == ["deep", "model.safetensors", "tokenizer.json"]


def test_a_killed_deepspeed_save_leaves_a_folder_the_resume_cleanup_removes(tmp_path):
    from affordvla.training.resume import remove_stale_checkpoint_temps

    left = folder_temp(tmp_path / "last.ckpt")
    assert left == tmp_path / ".last.ckpt.tmp" and not left.exists()
    (left / "checkpoint").mkdir(parents=True)
    (left / "checkpoint" / "mp_rank_00_model_states.pt").write_bytes(b"partial")
    assert remove_stale_checkpoint_temps(tmp_path) == [(left, 7)] and _names(tmp_path) == []


def test_importing_the_module_does_not_import_torch():
    code = "import sys, affordvla.utils.io; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
