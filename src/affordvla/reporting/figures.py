"""Figures shared by evaluation, the run report and the training image logger: rollout videos,
mask overlays (predicted affordance probability, selected top-k patches, ground-truth outline),
loss curves, GIFs. numpy / matplotlib / PIL only (no training or serving stack)."""

from __future__ import annotations

import csv
import math
import textwrap
from pathlib import Path

import numpy as np

from affordvla.utils.io import atomic_path
from affordvla.utils.stats import wilson_interval


# ---- outputs ---------------------------------------------------------------------------------
def write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    # lazy: evaluate imports this module; av costs +40 ms, over 10% of `evaluate --help` (0.37 s)
    import av

    h, w = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2
    # PyAV picks the container from the extension: the temporary name keeps ``.mp4``
    with atomic_path(path, fsync=False, suffix=".mp4") as tmp, av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": "20"}
        for f in frames:
            for pkt in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h, :w]), format="rgb24")):
                container.mux(pkt)
        for pkt in stream.encode():
            container.mux(pkt)


def overlay(image: np.ndarray, probs: np.ndarray | None, selected: np.ndarray | None) -> np.ndarray:
    """The predicted mask as a red tint (alpha = probability) and selected patches as green boxes."""
    img = image.astype(np.float32)
    h, w = img.shape[:2]
    if probs is not None:
        gh, gw = probs.shape
        up = np.kron(probs.astype(np.float32), np.ones((math.ceil(h / gh), math.ceil(w / gw)), np.float32))[:h, :w]
        a = 0.6 * up[..., None]
        img = img * (1 - a) + np.array([255.0, 30.0, 30.0]) * a
        if selected is not None:
            ph, pw = h / gh, w / gw
            for idx in np.asarray(selected).reshape(-1):
                r, c = divmod(int(idx), gw)
                y0, y1, x0, x1 = int(r * ph), int((r + 1) * ph) - 1, int(c * pw), int((c + 1) * pw) - 1
                for y, x in ((slice(y0, y0 + 1), slice(x0, x1 + 1)), (slice(y1, y1 + 1), slice(x0, x1 + 1)),
                             (slice(y0, y1 + 1), slice(x0, x0 + 1)), (slice(y0, y1 + 1), slice(x1, x1 + 1))):
                    img[y, x] = (40.0, 255.0, 40.0)
    return np.clip(img, 0, 255).astype(np.uint8)


def overlay_grid(arrays: dict[str, np.ndarray], views: list[str], max_frames: int) -> np.ndarray | None:
    frames = arrays.get("query_frames")
    if frames is None or frames.ndim != 5 or len(frames) == 0:
        return None
    idx = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    rows = []
    for vi, v in enumerate(views):
        probs, sel = arrays.get(f"aff_probs.{v}"), arrays.get(f"aff_selected.{v}")
        rows.append(np.concatenate([overlay(frames[i, vi], None if probs is None else probs[i],
                                            None if sel is None else np.flatnonzero(sel[i])) for i in idx], axis=1))
    return np.concatenate(rows, axis=0)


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
    # lazy: matplotlib costs +0.4 s; evaluate (whose --help takes 0.37 s) imports this module and never plots
    import matplotlib

    matplotlib.use("Agg")
    # lazy: as above, and only after the Agg backend is chosen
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
    with atomic_path(path, fsync=False, suffix=".png") as tmp:  # savefig picks the format from the extension
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return True


def _outline(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(bool)
    edge = np.zeros_like(m)
    edge[1:-1, 1:-1] = m[1:-1, 1:-1] & ~(m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:])
    return edge


def mask_grid(policy, batch: dict, max_samples: int = 6) -> np.ndarray | None:
    """Held-out frames: GT outline, predicted mask and selected patches, a column per sample."""
    # lazy: torch costs +1.2 s; evaluate (whose --help takes 0.37 s) imports this module without it
    import torch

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
    # lazy: evaluate imports this module; av costs +40 ms, over 10% of `evaluate --help` (0.37 s)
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
    with atomic_path(gif, fsync=False, suffix=".gif") as tmp:  # PIL picks the format from the extension
        imgs[0].save(tmp, save_all=True, append_images=imgs[1:], duration=int(1000 * step / fps), loop=0)
    return True


def ablation_figure(table, results, path: Path, sim: str | None = None, setting: str = "") -> bool:
    """One bar per row of an ablation table: our success pooled over seeds with its 95% Wilson
    interval (error bar), and the paper's LIBERO number as a marker. ``table``: an
    :class:`affordvla.reporting.tables.AblationTable`; ``results``: row key or experiment -> the
    seeds' :class:`affordvla.reporting.tables.SeedResult`. Rows not evaluated get no bar (their label says so). Returns
    whether a figure was written (False: no row has a sim result)."""
    # lazy: matplotlib costs +0.4 s (see plot_losses); reporting.tables is this module's importer's neighbour
    import matplotlib
    from affordvla.reporting.tables import summarise_row

    matplotlib.use("Agg")
    # lazy: as above, and only after the Agg backend is chosen
    import matplotlib.pyplot as plt

    by_row = {table.row(name).key: summarise_row(list(seeds)) for name, seeds in (results or {}).items()}
    labels, ours, lo, hi, paper = [], [], [], [], []
    for r in table.rows:
        s = by_row.get(r.key)
        t = s.tally if s is not None else None
        paper.append(r.libero)
        if t is None or not t.episodes:
            labels.append(textwrap.fill(r.label, 22) + "\n(not evaluated)")
            ours.append(np.nan), lo.append(0.0), hi.append(0.0)
            continue
        rate = 100.0 * t.successes / t.episodes
        a, b = wilson_interval(t.successes, t.episodes)
        labels.append(textwrap.fill(r.label, 22)
                      + f"\n{t.successes}/{t.episodes}, {len(s.evaluated)} seed{'s' * (len(s.evaluated) != 1)}")
        ours.append(rate), lo.append(rate - 100 * a), hi.append(100 * b - rate)
    if all(np.isnan(v) for v in ours):
        return False
    fig, ax = plt.subplots(figsize=(1.9 * len(labels) + 1.5, 4.2))
    x = np.arange(len(labels))
    ax.bar(x, np.nan_to_num(ours), yerr=[lo, hi], capsize=5, color="#4c72b0", alpha=0.85,
           label=f"ours: {sim or 'sim'} success, pooled over seeds (95% Wilson CI)")
    ax.scatter(x, paper, marker="D", color="#dd8452", zorder=3, label="paper: LIBERO average")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success rate (%)")
    # wrapped to the figure's width (~0.11 inch per character at 9 pt): a long setting is not clipped
    width = max(40, int((1.9 * len(labels) + 1.5) / 0.11))
    ax.set_title(textwrap.fill(f"{table.title}" + (f" ({setting})" if setting else ""), width), fontsize=9)
    ax.legend(fontsize=7, loc="upper left", ncol=2, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path, fsync=False, suffix=path.suffix) as tmp:
        fig.savefig(tmp, dpi=130)
    plt.close(fig)
    return True
