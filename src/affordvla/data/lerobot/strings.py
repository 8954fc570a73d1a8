"""Adding per-frame string columns to an existing LeRobot v3.0 dataset.

LeRobot's loader reads the data parquet files with the feature schema from meta/info.json, so a
column that info.json does not declare (or a declared one that a file lacks) makes it fail: both the
parquet files and info.json change together. The update is staged (new files are written next to
the old ones), then each file is renamed over its original, info.json last; if anything fails, the
originals (kept as hard links until the end) are put back.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from affordvla.utils.io import commit_temp, staged_temp

from ._common import DATA_DIR, DEFAULT_FEATURES, INFO_PATH, V21, V30, read_json, write_json
from .errors import DatasetFormatError

STRING_FEATURE = {"dtype": "string", "shape": [1], "names": None}


def _data_files(root: Path) -> list[Path]:
    """Data files in the order their rows form the global frame table (as the reader reads them)."""
    return sorted((root / DATA_DIR).glob("*/*.parquet"))


def _with_columns(table: pa.Table, new: dict[str, list[str]]) -> pa.Table:
    for name, values in new.items():
        if name in table.column_names:
            table = table.drop_columns([name])
        table = table.append_column(pa.field(name, pa.string()), pa.array(values, pa.string()))
    meta = dict(table.schema.metadata or {})
    raw = meta.get(b"huggingface")
    if raw:  # keep the `datasets` feature description in step with the columns
        try:
            hf = json.loads(raw)
            feats = hf.setdefault("info", {}).setdefault("features", {})
            for name in new:
                feats[name] = {"dtype": "string", "_type": "Value"}
            meta[b"huggingface"] = json.dumps(hf).encode()
        except (ValueError, AttributeError):
            meta.pop(b"huggingface", None)
        table = table.replace_schema_metadata(meta)
    return table


def _stage_file(path: Path, table: pa.Table) -> Path:
    """Write ``table`` to a temporary file beside ``path``; returns the temporary path."""
    with staged_temp(path) as tmp:  # fsynced now, renamed by _swap once every file is staged
        pq.write_table(table, tmp, compression="snappy")
    return tmp


def _swap(tmp: Path, path: Path) -> None:
    commit_temp(tmp, path, fsync=False)


def _backup(path: Path) -> Path:
    bak = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.bak")
    try:
        os.link(path, bak)
    except OSError:
        shutil.copy2(path, bak)
    return bak


def add_string_columns(root: str | Path, columns: dict[str, Sequence[str]]) -> None:
    """Add (or replace) per-frame string columns of a v3.0 dataset and declare them in info.json.

    ``columns`` maps a column name to one string per frame, in global row order (the order of
    ``LeRobotReader(root).column("index")``). The features are declared as
    ``{"dtype": "string", "shape": [1], "names": null}``.
    """
    root = Path(root)
    info_path = root / INFO_PATH
    if not info_path.is_file():
        raise DatasetFormatError(f"missing {info_path}", path=info_path,
                                 fix="point root at a LeRobot dataset folder (the one holding meta/info.json)")
    info = read_json(info_path)
    version = info.get("codebase_version")
    if version == V21:
        raise DatasetFormatError(
            f"{root} is a codebase v2.1 dataset; only v3.0 is supported for writing", path=info_path,
            fix="convert it to v3.0 first (lerobot.datasets.v30.convert_dataset_v21_to_v30, or read it with "
            "LeRobotReader and rewrite it with LeRobotWriter)",
        )
    if version != V30:
        raise DatasetFormatError(f"unknown codebase_version {version!r} in {info_path}", path=info_path,
                                 fix="only v3.0 datasets can be written to")
    if not isinstance(columns, dict) or not columns:
        raise DatasetFormatError("columns must be a non-empty dict of name -> strings", fix="pass {name: values}")
    features = info.get("features") or {}
    for name in columns:
        if not isinstance(name, str) or not name or "/" in name:
            raise DatasetFormatError(f"bad column name {name!r}", fix="use a non-empty name without '/'")
        if name in DEFAULT_FEATURES or name == "task":
            raise DatasetFormatError(f"{name!r} is a reserved LeRobot column", fix="choose another name")
        if name in features and features[name].get("dtype") != "string":
            raise DatasetFormatError(
                f"{name!r} is already a {features[name].get('dtype')} feature in {info_path}", path=info_path,
                fix="choose another name (only string features can be replaced)",
            )
    files = _data_files(root)
    if not files:
        raise DatasetFormatError(f"no data parquet files under {root / DATA_DIR}", path=root / DATA_DIR,
                                 fix="restore the data/ folder")
    counts = [pq.read_metadata(p).num_rows for p in files]
    total = sum(counts)
    values: dict[str, list[str]] = {}
    for name, vals in columns.items():
        vals = list(vals)
        if len(vals) != total:
            raise DatasetFormatError(
                f"column {name!r} has {len(vals)} values but {root} has {total} frames "
                f"(in {len(files)} data file(s))", path=root / DATA_DIR,
                fix="give exactly one string per frame, in global row order",
            )
        bad = next((i for i, v in enumerate(vals) if not isinstance(v, str)), None)
        if bad is not None:
            raise DatasetFormatError(f"column {name!r}: value at row {bad} is {type(vals[bad]).__name__}, not str",
                                     fix="pass strings (encode other data, e.g. as JSON or base64)")
        values[name] = vals

    staged: list[tuple[Path, Path]] = []
    try:
        offset = 0
        for path, n in zip(files, counts, strict=True):
            table = _with_columns(pq.read_table(path), {k: v[offset : offset + n] for k, v in values.items()})
            staged.append((_stage_file(path, table), path))
            offset += n
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise

    new_features = dict(features)
    for name in columns:
        new_features[name] = dict(STRING_FEATURE)
    new_info = {**info, "features": new_features}

    backups: list[tuple[Path, Path]] = []
    swapped: list[Path] = []
    try:
        for _, path in staged:
            backups.append((_backup(path), path))
        backups.append((_backup(info_path), info_path))
        for tmp, path in staged:
            _swap(tmp, path)
            swapped.append(path)
        write_json(info_path, new_info)
        swapped.append(info_path)
    except BaseException:
        # Put back what was replaced (a backup is a hard link: renaming it over an untouched
        # original would be a no-op that leaves the link behind, so those are just removed).
        for bak, path in backups:
            if path in swapped:
                commit_temp(bak, path, fsync=False)
            else:
                bak.unlink(missing_ok=True)
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    for bak, _ in backups:
        bak.unlink(missing_ok=True)
