"""Atomic writes: the one place in affordvla that writes a file or a folder under a temporary name
beside its target and renames it into place, so a reader (or a crash) sees the old content or the
new, never a half-written one.

Files: ``atomic_write_bytes`` / ``atomic_write_text`` / ``atomic_torch_save`` for whole contents,
``atomic_open`` for a writer that wants a binary file object, ``atomic_path`` for one that wants a
file name. All go through ``.<name>.<random>.tmp`` in the target's folder (``.tmp<suffix>`` with
``suffix=``, for writers that choose the format from the extension; same file system, so
``os.replace`` is atomic), fsync the file before the rename unless ``fsync=False``, optionally fsync
the folder after it (``fsync_dir=True``: the rename itself survives a power cut), and remove the
temporary file if anything raises. ``mode=None`` gives the file the permissions a plain ``open()``
would (``0o666 & ~umask``); an int sets them explicitly.

Staged writes (write now, rename later, e.g. several files swapped together or a stream written
over minutes): ``staged_temp`` / ``temp_beside`` + ``commit_temp``.

Folders: ``atomic_folder`` yields an empty ``.<name>.tmp`` sibling (or, ``unique=True``, a folder
in a fresh scratch folder) to fill, then swaps it in with ``swap_folder``, which keeps an existing
target aside until the new folder is in place. ``atomic_merge`` renames the files written into a
scratch folder over their namesakes in a folder, one by one.

Only the standard library is imported here (this module is imported by light commands and the
inference side); ``atomic_torch_save`` imports torch when it is called.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _fsync_file(path: str | Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _fsync_folder(path: str | Path) -> None:
    """fsync a folder (makes a rename in it durable); best effort: some file systems refuse."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def temp_beside(path: str | Path, *, mode: int | None = None, suffix: str = "") -> Path:
    """A fresh, empty ``.<name>.<random>.tmp<suffix>`` file in ``path``'s folder (created, with the
    parents). ``suffix`` (e.g. ``".png"``) is for writers that choose the format from the file
    extension (PIL, matplotlib, PyAV)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{suffix}")
    try:
        os.fchmod(fd, _default_mode() if mode is None else mode)  # mkstemp creates 0600
    except BaseException:
        os.unlink(tmp)
        raise
    finally:
        os.close(fd)
    return Path(tmp)


def commit_temp(tmp: str | Path, path: str | Path, *, fsync: bool = True, fsync_dir: bool = False) -> None:
    """Rename the finished temporary file ``tmp`` over ``path`` (fsyncing it first, if asked)."""
    if fsync:
        _fsync_file(tmp)
    os.replace(tmp, path)
    if fsync_dir:
        _fsync_folder(Path(path).parent)


@contextlib.contextmanager
def staged_temp(path: str | Path, *, fsync: bool = True, mode: int | None = None,
                suffix: str = "") -> Iterator[Path]:
    """Yield a temporary file name beside ``path`` to write; on success fsync it and leave it for a
    later :func:`commit_temp`, on an error remove it."""
    tmp = temp_beside(path, mode=mode, suffix=suffix)
    try:
        yield tmp
        if fsync:
            _fsync_file(tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_path(path: str | Path, *, fsync: bool = True, fsync_dir: bool = False,
                mode: int | None = None, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary file name to write ``path`` through; it replaces ``path`` only on success.
    ``suffix``: see :func:`temp_beside` (``atomic_path(p, suffix=p.suffix)`` for an extension-driven writer)."""
    with staged_temp(path, fsync=False, mode=mode, suffix=suffix) as tmp:
        yield tmp
        commit_temp(tmp, path, fsync=fsync, fsync_dir=fsync_dir)


@contextlib.contextmanager
def atomic_open(path: str | Path, *, fsync: bool = True, fsync_dir: bool = False,
                mode: int | None = None) -> Iterator[BinaryIO]:
    """Yield a binary file object writing ``path`` atomically."""
    with atomic_path(path, fsync=fsync, fsync_dir=fsync_dir, mode=mode) as tmp, open(tmp, "wb") as fh:
        yield fh


def atomic_write_bytes(path: str | Path, data: bytes, *, fsync: bool = True, fsync_dir: bool = False,
                       mode: int | None = None) -> None:
    with atomic_open(path, fsync=fsync, fsync_dir=fsync_dir, mode=mode) as fh:
        fh.write(data)


def atomic_write_text(path: str | Path, text: str, *, fsync: bool = True, fsync_dir: bool = False,
                      mode: int | None = None) -> None:
    """``text`` as UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync, fsync_dir=fsync_dir, mode=mode)


def atomic_torch_save(obj: Any, path: str | Path, *, fsync: bool = True, fsync_dir: bool = False,
                      mode: int | None = None) -> None:
    """``torch.save(obj)`` into ``path`` atomically."""
    # torch is imported here, not at the top: this module is imported by the inference side and by
    # light commands that must not pay torch's import time (or need torch at all) to write a file
    import torch

    with atomic_open(path, fsync=fsync, fsync_dir=fsync_dir, mode=mode) as fh:
        out = _WriteErrors(fh)
        try:
            torch.save(obj, out)
        except RuntimeError:
            if out.error is not None:  # torch's zip writer reports a failed write as "unexpected pos"
                raise out.error from None
            raise


class _WriteErrors:
    """A binary file's ``write``, keeping the OSError (no space left, a quota, a size limit) that
    torch's writer would otherwise turn into a RuntimeError without its errno."""

    def __init__(self, fh: BinaryIO) -> None:
        self.fh, self.error, self.written = fh, None, 0

    def write(self, data) -> int:
        try:
            n = self.fh.write(data)
        except OSError as exc:
            self.error = exc
            raise
        self.written += n
        return n

    def flush(self) -> None:
        self.fh.flush()


def folder_temp(path: str | Path) -> Path:
    """The fixed ``.<name>.tmp`` folder beside ``path`` that :func:`atomic_folder` fills (not
    created here): a fixed name, so the leftover of a killed write is found and cleared (the DeepSpeed
    strategy's checkpoint folders use it too, and resume's cleanup knows it)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp")


def swap_folder(new: str | Path, path: str | Path, *, aside: str | Path | None = None) -> None:
    """Rename the finished folder ``new`` to ``path``, never deleting an existing ``path`` before
    ``new`` is in place: it is first renamed to ``aside`` (default ``.<name>.old`` beside ``path``;
    same file system), renamed back if renaming ``new`` fails, and deleted once ``new`` is in place.
    A reader sees the old folder or the new one (neither only between the two renames); a crash
    leaves at least one of them whole. A leftover ``aside`` is deleted, but only after ``new`` is in
    place when ``path`` is missing (it may then be the only copy of the old folder)."""
    new, path = Path(new), Path(path)
    aside = path.with_name(f".{path.name}.old") if aside is None else Path(aside)
    moved = path.exists()
    if moved:
        if aside.exists():
            shutil.rmtree(aside)
        os.replace(path, aside)
    try:
        os.replace(new, path)
    except BaseException:
        if moved:
            os.replace(aside, path)
        raise
    shutil.rmtree(aside, ignore_errors=True)


@contextlib.contextmanager
def atomic_folder(path: str | Path, *, replace: bool = True, unique: bool = False) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path`` to fill; on success it replaces ``path``
    through :func:`swap_folder` (an existing ``path`` is kept aside until the new folder is in place),
    on an error it is removed. Without ``replace`` an existing ``path`` raises ``FileExistsError``
    and is left alone. Readers never see a half-written folder.

    The temporary folder is :func:`folder_temp`'s fixed ``.<name>.tmp`` (a leftover of an earlier,
    killed write is removed first; the old folder waits as ``.<name>.old``), or with ``unique``
    ``.<name>.<random>.tmp/<name>`` in a fresh scratch folder that also holds the old folder
    (``previous``) during the swap and is removed afterwards: concurrent writers of one ``path``
    don't collide (the last to finish wins), but a killed write's scratch folder is not cleared."""
    path = Path(path)
    if unique:
        path.parent.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
        tmp, aside = scratch / path.name, scratch / "previous"
        tmp.mkdir()
    else:
        scratch = tmp = folder_temp(path)
        aside = None
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    try:
        yield tmp
        if path.exists() and not replace:
            raise FileExistsError(f"{path} exists")
        swap_folder(tmp, path, aside=aside)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)  # gone already after a plain successful swap


@contextlib.contextmanager
def atomic_merge(path: str | Path) -> Iterator[Path]:
    """Yield an empty scratch folder ``.save.<random>`` inside the folder ``path`` (created) to write
    files into; on success each file is renamed over the same relative name in ``path``: every file
    is replaced atomically (not the set), and files of ``path`` not written are kept. The scratch
    folder is removed either way. Nothing is fsynced."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path, prefix=".save."))
    try:
        yield tmp
        for src in sorted(tmp.rglob("*")):
            if src.is_file():
                dst = path / src.relative_to(tmp)
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


__all__ = ["atomic_folder", "atomic_merge", "atomic_open", "atomic_path", "atomic_torch_save", "atomic_write_bytes",
           "atomic_write_text", "commit_temp", "folder_temp", "staged_temp", "swap_folder", "temp_beside"]
