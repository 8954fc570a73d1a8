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

import html
import json
import shutil
from pathlib import Path


from affordvla.reporting.figures import mask_grid, mp4_to_gif, plot_losses, read_metrics_csv
from affordvla.utils.io import atomic_path, atomic_write_text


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

            big = Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST)
            with atomic_path(rep / "masks.png", fsync=False, suffix=".png") as tmp:  # PIL: format from the extension
                big.save(tmp)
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
