"""Compose every experiment at every scale and every ablate preset's rows, and write each resolved
config as YAML (one file per combination), for a key-by-key comparison across a refactor:

    python tools/config_snapshot.py OUT_DIR          # snapshot
    python tools/config_snapshot.py OUT_DIR --diff OTHER_DIR

``run_dir`` (a timestamp) is fixed so two snapshots compare; environment interpolations resolve
against this process's environment.
"""

from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

from omegaconf import OmegaConf


def combinations() -> dict[str, list[str]]:
    from affordvla.ablation.ablate import load_preset, preset_overrides, presets
    from affordvla.config.store import config_dir, experiment_files

    scales = sorted(p.stem for p in (config_dir() / "scale").glob("*.yaml"))
    combos: dict[str, list[str]] = {}
    for exp in sorted(experiment_files()):
        combos[f"{exp}"] = [f"experiment={exp}"]
        for s in scales:
            combos[f"{exp}@{s}"] = [f"experiment={exp}", f"scale={s}"]
    from affordvla.reporting.tables import ABLATIONS

    rows = sorted({r.experiment for t in ABLATIONS.values() for r in t.rows})
    for name in sorted(presets()):
        preset = load_preset(name)
        for exp in rows:
            combos[f"ablate-{name}-{exp}"] = [f"experiment={exp}", *preset_overrides(preset, exp)]
    return combos


def snapshot(out: Path) -> int:
    from affordvla.config.store import compose_config

    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for name, overrides in combinations().items():
        try:
            cfg = compose_config([*overrides, "run_dir=runs/snapshot"])
            text = OmegaConf.to_yaml(cfg, resolve=True)
        except Exception as exc:  # noqa: BLE001 - a combination that does not compose is recorded as such
            text = f"# does not compose: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}\n"
        (out / f"{name}.yaml").write_text(text)
        n += 1
    print(f"{n} composed configs written to {out}")
    return 0


def diff(a: Path, b: Path) -> int:
    names = sorted({p.name for p in a.glob("*.yaml")} | {p.name for p in b.glob("*.yaml")})
    bad = 0
    for n in names:
        pa, pb = a / n, b / n
        ta = pa.read_text().splitlines() if pa.exists() else ["(missing)"]
        tb = pb.read_text().splitlines() if pb.exists() else ["(missing)"]
        if ta != tb:
            bad += 1
            print("".join(f"{line}\n" for line in difflib.unified_diff(ta, tb, str(pa), str(pb), lineterm="", n=1)))
    print(f"{len(names)} configs compared, {bad} differ")
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--diff", type=Path, default=None, help="compare OUT with this earlier snapshot folder")
    a = ap.parse_args(argv)
    return diff(a.diff, a.out) if a.diff else snapshot(a.out)


if __name__ == "__main__":
    sys.exit(main())
