"""The run report: what a training run learned, in one folder (``<run_dir>/report``).

``index.html`` and ``report.md`` (same content), plus:
- ``losses.png``: train/loss_act and train/loss_aff over steps, stage boundaries marked, and the
  held-out mask IoU at each validation;
- ``masks.png``: held-out frames with the ground-truth outline (yellow), the predicted mask (red
  tint) and the selected top-k patches (green boxes), one row per view;
- ``rollout.gif`` (+ the sim evaluation's mp4 and overlay): the final checkpoint in the simulator;
- ``report.json``: every number shown, machine readable; ``config.yaml``: the resolved config.
"""
from __future__ import annotations

import csv
import html
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from affordvla.utils.io import atomic_write_text


def read_metrics_csv(path: Path) -> dict[str, list[tuple[int, float]]]:
    """Lightning CSVLogger metrics: column -> [(step, value)] for the rows that have a value."""
    series: dict[str, list[tuple[int, float]]] = {}
    if not path.exists():
        return series
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            step = row.get("step")
            if step in (None, ""):
                continue
            for key, val in row.items():
                if key in ("step", "epoch") or val in (None, ""):
                    continue
                try:
                    series.setdefault(key, []).append((int(float(step)), float(val)))
                except ValueError:
                    continue
    return series


def plot_losses(series: dict, stages: list[dict], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in ("train/loss_act", "train/loss_aff") if k in series]
    if not keys:
        return False
    has_val = "val/mask_iou" in series
    fig, axes = plt.subplots(1, 2 if has_val else 1, figsize=(11 if has_val else 6, 3.6), squeeze=False)
    ax = axes[0, 0]
    for key, colour in zip(keys, ("tab:blue", "tab:red")):
        steps, vals = zip(*series[key])
        ax.plot(steps, vals, color=colour, alpha=0.35, linewidth=0.8)
        if len(vals) >= 5:
            w = max(1, len(vals) // 25)
            smooth = np.convolve(vals, np.ones(w) / w, mode="valid")
            ax.plot(steps[w - 1:], smooth, color=colour, label=key)
        else:
            ax.plot(steps, vals, color=colour, label=key)
    for s in stages[1:]:
        ax.axvline(s["start"], color="k", linestyle="--", linewidth=0.8)
    for s in stages:
        ax.text(s["start"], 1.0, f" {s['name']}", transform=ax.get_xaxis_transform(), va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("training losses (both stages)")
    ax.legend(fontsize=8, loc="lower left")
    if has_val:
        ax2 = axes[0, 1]
        for key in sorted(k for k in series if k.startswith("val/mask_iou")):
            steps, vals = zip(*series[key])
            ax2.plot(steps, vals, marker="o", markersize=3, label=key)
        for s in stages[1:]:
            ax2.axvline(s["start"], color="k", linestyle="--", linewidth=0.8)
        ax2.set_ylim(0, 1)
        ax2.set_xlabel("step")
        ax2.set_title("held-out mask IoU")
        ax2.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return True


def _outline(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(bool)
    edge = np.zeros_like(m)
    edge[1:-1, 1:-1] = m[1:-1, 1:-1] & ~(m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:])
    return edge


def mask_grid(policy, batch: dict, max_samples: int = 6) -> np.ndarray | None:
    """Held-out frames: GT outline, predicted mask and selected patches, a column per sample."""
    import torch

    from affordvla.evaluate import overlay

    n = min(max_samples, len(batch["instruction"]))
    sub = {k: (v[:n] if hasattr(v, "__getitem__") and not isinstance(v, str) else v) for k, v in batch.items()}
    with torch.inference_mode():
        out = policy.predict_action(sub, generator=torch.Generator().manual_seed(0))
    if "affordance_logits" not in out:
        return None
    probs = torch.sigmoid(out["affordance_logits"].float()).cpu().numpy()
    sel = out.get("selection")
    sel = None if sel is None else sel.float().cpu()
    images = sub["images"].cpu()
    if images.dtype != torch.uint8:
        images = (images.float().clamp(0, 1) * 255).to(torch.uint8) if images.float().max() <= 1.0 else images.to(torch.uint8)
    images = images.permute(0, 1, 3, 4, 2).numpy()
    gt = sub.get("masks")
    rows = []
    for v in range(images.shape[1]):
        cells = []
        for i in range(n):
            w = None if sel is None else sel[i, v].numpy()
            chosen = None if w is None else np.flatnonzero(w > 0)
            cell = overlay(images[i, v], probs[i, v], chosen)
            if gt is not None:
                g = gt[i, v].float().cpu().numpy()
                if g.shape != cell.shape[:2]:
                    g = np.asarray(torch.nn.functional.interpolate(torch.from_numpy(g)[None, None], size=cell.shape[:2],
                                                                   mode="nearest")[0, 0])
                cell[_outline(g >= 0.5)] = (255, 230, 0)
            cells.append(cell)
        rows.append(np.concatenate(cells, axis=1))
    return np.concatenate(rows, axis=0)


def mp4_to_gif(mp4: Path, gif: Path, max_frames: int = 80, fps: int = 10) -> bool:
    import av
    from PIL import Image

    try:
        with av.open(str(mp4)) as c:
            frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    except (OSError, av.error.FFmpegError):
        return False
    if not frames:
        return False
    step = max(1, math.ceil(len(frames) / max_frames))
    imgs = [Image.fromarray(f) for f in frames[::step]]
    tmp = gif.with_name(f".{gif.name}.tmp.gif")
    imgs[0].save(tmp, save_all=True, append_images=imgs[1:], duration=int(1000 * step / fps), loop=0)
    tmp.replace(gif)
    return True


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _f(x: float | None, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def write_report(run_dir: str | Path, *, final_metrics: dict[str, float], stages: list[dict],
                 views: list[str], policy=None, val_batch: dict | None = None,
                 sim_result: dict | None = None, sim_status: dict | None = None,
                 targets: dict[str, float] | None = None, title: str = "affordvla run report") -> Path:
    run_dir = Path(run_dir)
    rep = run_dir / "report"
    rep.mkdir(parents=True, exist_ok=True)
    series = read_metrics_csv(run_dir / "logs" / "metrics.csv")
    files: dict[str, str] = {}
    if plot_losses(series, stages, rep / "losses.png"):
        files["losses"] = "losses.png"
    if policy is not None and val_batch is not None:
        grid = mask_grid(policy, val_batch)
        if grid is not None:
            from PIL import Image

            tmp = rep / ".masks.tmp.png"
            Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST).save(tmp)
            tmp.replace(rep / "masks.png")
            files["masks"] = "masks.png"
    if sim_result is not None:
        eval_dir = Path(sim_result.get("out") or "")
        media = sim_result.get("media", {})
        if media.get("videos"):
            src = eval_dir / media["videos"][0]
            if src.exists():
                shutil.copyfile(src, rep / "rollout.mp4")
                files["rollout_mp4"] = "rollout.mp4"
                if mp4_to_gif(src, rep / "rollout.gif", fps=int(sim_result.get("spec", {}).get("control_freq", 10))):
                    files["rollout_gif"] = "rollout.gif"
        if media.get("overlays"):
            src = eval_dir / media["overlays"][0]
            if src.exists():
                shutil.copyfile(src, rep / "rollout_affordance.png")
                files["rollout_affordance"] = "rollout_affordance.png"
    if (run_dir / "config.yaml").exists():
        shutil.copyfile(run_dir / "config.yaml", rep / "config.yaml")
    phases_path = run_dir / "phases.json"
    phases = json.loads(phases_path.read_text()) if phases_path.exists() else {}

    iou = {v: final_metrics.get(f"val/mask_iou/{v}") for v in views}
    numbers = {
        "success_rate": None if sim_result is None else sim_result.get("success_rate"),
        "success_ci95": None if sim_result is None else sim_result.get("success_ci95"),
        "sim_episodes": None if sim_result is None else sim_result.get("episodes"),
        "mask_iou": final_metrics.get("val/mask_iou"), "mask_iou_per_view": iou,
        "mask_hit": final_metrics.get("val/mask_hit"), "action_mse": final_metrics.get("val/action_mse"),
        "phases": phases, "files": files, "targets": targets or {},
        "sim_status": sim_status,
    }
    atomic_write_text(rep / "report.json", json.dumps(numbers, indent=1))

    # ---- markdown --------------------------------------------------------------------------
    t = targets or {}
    md = [f"# {title}", "", f"Run: `{run_dir}`", "", "## Results", "", "| metric | value | target |", "|---|---|---|"]
    if sim_result is not None and sim_result.get("success_rate") is not None:
        lo, hi = sim_result["success_ci95"]
        md.append(f"| sim success ({sim_result['episodes']} episodes) | {_pct(sim_result['success_rate'])} "
                  f"(95% CI {_pct(lo)} to {_pct(hi)}) | {'>= ' + _pct(t['success_rate']) if 'success_rate' in t else ''} |")
    else:
        md.append(f"| sim success | not measured ({(sim_status or {}).get('status', 'no evaluation')}) | |")
    md.append(f"| held-out mask IoU (all views) | {_f(numbers['mask_iou'])} | {'>= ' + str(t['mask_iou']) if 'mask_iou' in t else ''} |")
    for v in views:
        md.append(f"| held-out mask IoU, {v} | {_f(iou[v])} | |")
    md.append(f"| top-1 patch on target (mask_hit) | {_f(numbers['mask_hit'])} | |")
    md.append(f"| held-out action MSE (env units) | {_f(numbers['action_mse'], 4)} | |")
    if sim_result is not None and sim_result.get("per_task"):
        md += ["", "Per instruction:", "", "| instruction | success | 95% CI |", "|---|---|---|"]
        for name, r in sim_result["per_task"].items():
            md.append(f"| {name} | {r['successes']}/{r['n']} | {_pct(r['ci95'][0])} to {_pct(r['ci95'][1])} |")
    if phases:
        md += ["", "## Wall time per phase", "", "| phase | seconds | detail |", "|---|---:|---|"]
        for name, p in phases.items():
            detail = ", ".join(f"{k}={v}" for k, v in p.items() if k != "seconds")
            md.append(f"| {name} | {p['seconds']:.1f} | {detail} |")
    md += ["", "## Training", ""]
    if "losses" in files:
        md.append("![losses](losses.png)")
    md += ["", "Stages: " + "; ".join(f"{s['name']} steps {s['start']}-{s['end']} (pool with {s['pool_with']})" for s in stages)]
    if "masks" in files:
        md += ["", "## Affordance on held-out frames", "",
               "Yellow: ground-truth outline. Red: predicted mask probability. Green: selected patches.", "",
               "![masks](masks.png)"]
    if "rollout_gif" in files or "rollout_affordance" in files:
        md += ["", "## A rollout of the final checkpoint", ""]
        if "rollout_gif" in files:
            md.append("![rollout](rollout.gif) ([mp4](rollout.mp4))")
        if "rollout_affordance" in files:
            md += ["", "What the policy saw at each query, with its predicted mask and selected patches:", "",
                   "![rollout affordance](rollout_affordance.png)"]
    md += ["", "## Resolved config", "", "[config.yaml](config.yaml)", ""]
    md_text = "\n".join(md) + "\n"
    atomic_write_text(rep / "report.md", md_text)
    atomic_write_text(rep / "index.html", _html(md_text, title, rep))
    return rep / "index.html"


def _html(md_text: str, title: str, rep: Path) -> str:
    """A small markdown subset (headings, tables, images, paragraphs) rendered to HTML."""
    import re

    out, table = [], []

    def flush():
        if table:
            rows = [r for r in table if not re.match(r"^\|[-:| ]+\|$", r)]
            cells = [[c.strip() for c in r.strip("|").split("|")] for r in rows]
            h = "".join(f"<th>{_inline(c)}</th>" for c in cells[0])
            body = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in cells[1:])
            out.append(f"<table><tr>{h}</tr>{body}</table>")
            table.clear()

    for line in md_text.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{_inline(line[level:].strip())}</h{level}>")
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
    flush()
    cfg = rep / "config.yaml"
    if cfg.exists():
        out.append(f"<pre>{html.escape(cfg.read_text())}</pre>")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:4px 8px}"
             "img{max-width:100%}pre{background:#f6f6f6;padding:1em;overflow:auto;font-size:12px}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(out)}</body></html>\n")


def _inline(text: str) -> str:
    import re

    text = html.escape(text)
    text = re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r"<img alt='\1' src='\2'>", text)
    text = re.sub(r"\[([^\]]+)\]\(([^)]+)\)", r"<a href='\2'>\1</a>", text)
    text = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", text)
    text = re.sub(r"`([^`]+)`", r"<code>\1</code>", text)
    return text
