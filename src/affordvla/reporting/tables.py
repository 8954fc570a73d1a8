"""The paper's published numbers as data, and renderers that put our results beside them.

Transcribed from ``afford-vla-paper.tex`` (labels in :attr:`BenchmarkTable.label` /
:attr:`AblationTable.label`): every compared method of the LIBERO per-suite and SimplerEnv
per-task table (``tab:benchmark_results``), the LIBERO-Plus per-category table
(``tab:main_results_plus``) and the four ablation tables. Cells the paper highlights keep their
marks (``best``: bold on dark blue, ``second``: light blue).

Renderers (``fmt="markdown"`` or ``"latex"``, booktabs) print the paper's rows in the paper's layout
and add *our* rows: a success rate in % with its 95% Wilson interval and the episode count, or a
marker (``not evaluated``, ``not run``, ``failed``, a status such as ``assets missing``) - never a
number that was not measured. Averages and totals are taken over the entries present only, and
say so when entries are missing.

- :func:`libero_table`, :func:`simpler_table`, :func:`benchmark_table` (both blocks, as in the
  paper), :func:`libero_plus_table` take evaluation results shaped like ``results.json`` of
  ``python -m affordvla.evaluate`` (``successes``, ``episodes``; ``success_rate`` alone is
  accepted with ``episodes``), one per suite / task / category, or ``{"status": "..."}``.
- :func:`ablation_table` takes, per row, the :class:`SeedResult` of each seed (``affordvla.ablate``
  builds them from run folders) and pools the seeds: successes and episodes summed.
"""

from __future__ import annotations

import dataclasses

import math
from pathlib import Path
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Optional, Sequence

from affordvla import cli
from affordvla.errors import ConfigError, InputError
from affordvla.utils.io import atomic_write_text
from affordvla.utils.stats import wilson_interval

FORMATS = ("markdown", "latex")
NOT_EVALUATED = "not evaluated"
NOT_RUN = "not run"
#: LaTeX packages the rendered tables need (put in the preamble)
LATEX_PACKAGES = r"\usepackage{booktabs} \usepackage{amssymb} \usepackage[table]{xcolor}"


# ============================================================================ paper data
@dataclass(frozen=True)
class PaperRow:
    """One compared method: its published values (%, one per column) and the paper's highlights."""

    method: str
    values: tuple[float, ...]
    best: tuple[int, ...] = ()  # column indices marked \best in the paper
    second: tuple[int, ...] = ()  # column indices marked \snd
    group: int = 0  # the paper separates groups of methods with a rule
    ours: bool = False  # the paper's own method (Afford-VLA)


@dataclass(frozen=True)
class BenchmarkTable:
    key: str
    title: str
    label: str  # the paper's \label
    columns: tuple[str, ...]  # display names; the last is the aggregate (Average / Total)
    keys: tuple[str, ...]  # result keys of the non-aggregate columns, in order
    aggregate: str  # "mean": mean of the columns; "pooled": over all episodes (LIBERO-Plus Total)
    rows: tuple[PaperRow, ...]
    notes: tuple[str, ...] = ()

    @property
    def paper_row(self) -> PaperRow:
        return next(r for r in self.rows if r.ours)

    def paper(self, method: str) -> dict[str, float]:
        """``{column key or 'average'/'total': value}`` of one method's published row."""
        row = next((r for r in self.rows if r.method == method), None)
        if row is None:
            raise KeyError(f"{self.key}: no method {method!r}; methods: {', '.join(r.method for r in self.rows)}")
        agg = "total" if self.aggregate == "pooled" else "average"
        return {**dict(zip(self.keys, row.values)), agg: row.values[-1]}


PUBLISHED = Path(__file__).resolve().parent / "published"


def _load_yaml(name: str) -> dict[str, Any]:
    import yaml

    return yaml.safe_load((PUBLISHED / name).read_text())


def _benchmarks() -> dict[str, BenchmarkTable]:
    data = _load_yaml("benchmarks.yaml")["benchmarks"]
    return {key: BenchmarkTable(
        key=key, title=t["title"], label=t["label"], columns=tuple(t["columns"]), keys=tuple(t["keys"]),
        aggregate=t["aggregate"], notes=tuple(t.get("notes", ())),
        rows=tuple(PaperRow(r["method"], tuple(float(v) for v in r["values"]), tuple(r.get("best", ())),
                            tuple(r.get("second", ())), int(r.get("group", 0)), bool(r.get("ours", False)))
                   for r in t["rows"]))
        for key, t in data.items()}


BENCHMARKS = _benchmarks()
LIBERO, SIMPLER, LIBERO_PLUS = BENCHMARKS["libero"], BENCHMARKS["simpler"], BENCHMARKS["libero_plus"]
#: the paper's Average/Total differs from the mean of its columns by more than rounding here
#: (checked by the tests; every other LIBERO / SimplerEnv row matches to 0.05)
PAPER_AVERAGE_EXCEPTIONS = {(e["table"], e["method"]): float(e["mean_of_columns"])
                            for e in _load_yaml("benchmarks.yaml")["average_exceptions"]}



@dataclass(frozen=True)
class AblationRow:
    key: str  # short row name (hard, soft, ...)
    experiment: str  # ablations/<experiment>.yaml
    label: str  # the paper's row label
    properties: tuple[bool | str, ...]  # True: checkmark, False: cross, str: as printed (High / Low)
    libero: float  # the paper's LIBERO average success (%)
    ours: bool = False  # the paper's proposed design (bold)


@dataclass(frozen=True)
class AblationTable:
    key: str
    title: str
    label: str  # the paper's \label
    first_column: str
    properties: tuple[str, ...]
    rows: tuple[AblationRow, ...]
    note: str = ""

    @property
    def experiments(self) -> list[str]:
        return [r.experiment for r in self.rows]

    def row(self, name: str) -> AblationRow:
        for r in self.rows:
            if name in (r.key, r.experiment):
                return r
        raise KeyError(f"table {self.key}: no row {name!r}; rows: {', '.join(r.key for r in self.rows)}")


def _ablations() -> dict[str, AblationTable]:
    """The tables of published/ablations.yaml, in file order; a row ``from: TABLE.ROW`` reuses that
    row (same experiment file, same paper number) with the given fields replaced."""
    tables: dict[str, AblationTable] = {}
    for key, t in _load_yaml("ablations.yaml")["ablations"].items():
        rows = []
        for r in t["rows"]:
            if "from" in r:
                src_table, _, src_row = r["from"].partition(".")
                base = tables[src_table].row(src_row)
                fields = {k: (tuple(v) if k == "properties" else v) for k, v in r.items() if k != "from"}
                rows.append(dataclasses.replace(base, **fields))
            else:
                rows.append(AblationRow(r["key"], r["experiment"], r["label"], tuple(r["properties"]), float(r["libero"]),
                                        bool(r.get("ours", False))))
        tables[key] = AblationTable(key=key, title=t["title"], label=t["label"], first_column=t["first_column"],
                                    properties=tuple(t["properties"]), rows=tuple(rows), note=t.get("note", ""))
    return tables


ABLATIONS: dict[str, AblationTable] = _ablations()


# ============================================================================ our results
@dataclass
class Tally:
    """Successes out of episodes; ``None`` rate when there are no episodes."""

    successes: int
    episodes: int

    @property
    def rate(self) -> float | None:
        return self.successes / self.episodes if self.episodes else None

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)


def tally(result: Mapping[str, Any] | None) -> Tally | None:
    """The counts of a ``results.json``-shaped dict; ``None`` for no result or a status-only one."""
    if not result:
        return None
    if result.get("status", "ok") != "ok" and "episodes" not in result:
        return None
    n = result.get("episodes", result.get("n"))
    if n is None:
        return None
    n = int(n)
    if "successes" in result and result["successes"] is not None:
        s = int(result["successes"])
    elif result.get("success_rate") is not None:
        s = int(round(float(result["success_rate"]) * n))
    else:
        return None
    if not 0 <= s <= n:
        raise ValueError(f"successes={s} not within [0, episodes={n}]")
    return Tally(s, n)


def status_of(result: Mapping[str, Any] | None) -> str:
    """The marker for an entry without counts."""
    if result is None:
        return NOT_EVALUATED
    status = str(result.get("status") or NOT_EVALUATED)
    return status if status != "ok" else "no episodes"


@dataclass
class SeedResult:
    """One ablation row x seed: training and sim outcome, and the run's final metrics."""

    seed: int
    train: str = NOT_RUN  # ok | failed | not run
    train_reason: str = ""
    sim: str = NOT_EVALUATED  # ok | failed | not evaluated
    sim_reason: str = ""
    successes: int | None = None
    episodes: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    run_dir: str = ""
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


#: metric columns of the ablation tables: (metrics.json key, header, digits)
METRIC_COLUMNS = (("val/mask_iou", "Mask IoU", 3), ("val/action_mse", "Action MSE", 4))


@dataclass
class RowSummary:
    """Seeds of one row pooled: sim counts summed over seeds whose evaluation finished."""

    seeds: list[int]
    trained: list[int]
    evaluated: list[int]
    tally: Tally | None
    metrics: dict[str, tuple[float, int]]  # key -> (mean over trained seeds that have it, count)
    status: str  # ok | partial | failed | not run
    problems: list[str]  # "seed 1: training failed: ..." etc.


def summarise_row(seeds: Sequence[SeedResult]) -> RowSummary:
    trained = [s for s in seeds if s.train == "ok"]
    evaluated = [s for s in trained if s.sim == "ok" and s.episodes is not None]
    t = Tally(sum(int(s.successes or 0) for s in evaluated), sum(int(s.episodes or 0) for s in evaluated)) if evaluated else None
    metrics: dict[str, tuple[float, int]] = {}
    for key, _, _ in METRIC_COLUMNS:
        vals = [float(s.metrics[key]) for s in trained if key in s.metrics and math.isfinite(float(s.metrics[key]))]
        if vals:
            metrics[key] = (sum(vals) / len(vals), len(vals))
    problems: list[str] = []
    for s in seeds:
        if s.train == "failed":
            problems.append(f"seed {s.seed}: training failed: {s.train_reason or 'unknown reason'}")
        elif s.train != "ok":
            problems.append(f"seed {s.seed}: {s.train}" + (f" ({s.train_reason})" if s.train_reason else ""))
        elif s.sim == "failed":
            problems.append(f"seed {s.seed}: sim evaluation failed: {s.sim_reason or 'unknown reason'}")
    if not seeds or all(s.train == NOT_RUN for s in seeds):
        status = NOT_RUN
    elif not trained:
        status = "failed"
    elif problems:
        status = "partial"
    else:
        status = "ok"
    return RowSummary([s.seed for s in seeds], [s.seed for s in trained], [s.seed for s in evaluated], t, metrics,
                      status, problems)


# ============================================================================ formatting
def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


_TEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
                "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}",
                "|": r"\textbar{}", "<": r"\textless{}", ">": r"\textgreater{}"}
_TEX_WORDS = {"π0.5": r"$\pi_{0.5}$", "π0": r"$\pi_0$"}


def tex_escape(text: str) -> str:
    out = "".join(_TEX_SPECIAL.get(c, c) for c in str(text))
    for word, tex in _TEX_WORDS.items():
        out = out.replace(word, tex)
    return out.replace("Top-K", "Top-$K$").replace("—", "--")


def _short(text: str, limit: int = 160) -> str:
    text = re.sub(r"\s+", " ", str(text)).strip()
    return text if len(text) <= limit else text[: limit - 1] + "…"


def pct(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{100.0 * x:.{digits}f}"


def format_tally(t: Tally | None, fmt: str, with_n: bool = True) -> str:
    """``62.5 [30.6, 86.3] (n=8)``: the rate and its 95% Wilson interval in %, and the episodes."""
    if t is None:
        return NOT_EVALUATED
    if t.episodes == 0:
        return "no episodes"
    lo, hi = t.ci95
    if fmt == "latex":
        n = f", n={t.episodes}" if with_n else ""
        return rf"{pct(t.rate)}\,{{\scriptsize[{pct(lo)}, {pct(hi)}]{n}}}"
    return f"{pct(t.rate)} [{pct(lo)}, {pct(hi)}]" + (f" (n={t.episodes})" if with_n else "")


def _paper_cell(value: float, marks: str, fmt: str) -> str:
    text = f"{value:.1f}"
    if fmt == "latex":
        if marks == "best":
            return rf"\cellcolor{{blue!25}}\textbf{{{text}}}"
        if marks == "second":
            return rf"\cellcolor{{blue!10}}{text}"
        return text
    if marks == "best":
        return f"**{text}**"
    if marks == "second":
        return f"_{text}_"
    return text


def _check_fmt(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ValueError(f"fmt={fmt!r}; valid: {', '.join(FORMATS)}")


def _md_table(header: Sequence[str], rows: Iterable[Sequence[str]], align: Sequence[str]) -> list[str]:
    lines = ["| " + " | ".join(_md_escape(h) for h in header) + " |",
             "|" + "|".join({"l": ":---", "c": ":---:", "r": "---:"}[a] for a in align) + "|"]
    lines += ["| " + " | ".join(_md_escape(c) for c in row) + " |" for row in rows]
    return lines


# ============================================================================ benchmark tables
def _normalise_key(key: str) -> str:
    k = re.sub(r"[\s\-]+", "_", str(key).strip().lower())
    return k[len("libero_"):] if k.startswith("libero_") and k != "libero_plus" else k


def _entries(table: BenchmarkTable, results: Mapping[str, Any] | None) -> dict[str, Mapping[str, Any] | None]:
    out: dict[str, Mapping[str, Any] | None] = {k: None for k in table.keys}
    for key, res in (results or {}).items():
        k = _normalise_key(key)
        if k not in out:
            raise ValueError(f"{table.title}: unknown entry {key!r}; valid: {', '.join(table.keys)}")
        if res is not None and not isinstance(res, Mapping):
            raise ValueError(f"{table.title}: entry {key!r} must be a results.json dict or {{'status': ...}}, "
                             f"got {type(res).__name__}")
        out[k] = res
    return out


def ours_cells(table: BenchmarkTable, results: Mapping[str, Any] | None, fmt: str = "markdown") -> list[str]:
    """Our row's cells: one per column, then the aggregate over the entries present."""
    _check_fmt(fmt)
    entries = _entries(table, results)
    tallies = {k: tally(v) for k, v in entries.items()}
    def marker(k: str) -> str:
        text = status_of(entries[k])
        return tex_escape(text) if fmt == "latex" else text

    cells = [format_tally(tallies[k], fmt) if tallies[k] is not None else marker(k) for k in table.keys]
    present = [k for k in table.keys if tallies[k] is not None and tallies[k].episodes > 0]
    n_all = len(table.keys)
    if not present:
        cells.append(NOT_EVALUATED)
        return cells
    incomplete = len(present) < n_all
    if table.aggregate == "pooled":
        pooled = Tally(sum(tallies[k].successes for k in present), sum(tallies[k].episodes for k in present))
        cell = format_tally(pooled, fmt)
        label = f"pooled over {len(present)}/{n_all}: {', '.join(present)}" if incomplete else ""
    else:
        mean = sum(tallies[k].rate for k in present) / len(present)
        ns = {tallies[k].episodes for k in present}
        if len(ns) == 1:  # equal episodes per entry: the mean is the pooled rate, and has its interval
            cell = format_tally(Tally(sum(tallies[k].successes for k in present), sum(tallies[k].episodes for k in present)), fmt)
        else:
            cell = f"{pct(mean)} (mean; unequal n)"
        label = f"mean of {len(present)}/{n_all}: {', '.join(present)}" if incomplete else ""
    if label:
        cell = f"{cell} ({label})" if fmt == "markdown" else rf"{cell} {{\scriptsize({tex_escape(label)})}}"
    cells.append(cell)
    return cells


def _benchmark_rows(table: BenchmarkTable, fmt: str) -> list[tuple[int, list[str]]]:
    rows = []
    for r in table.rows:
        cells = [_paper_cell(v, "best" if i in r.best else "second" if i in r.second else "", fmt)
                 for i, v in enumerate(r.values)]
        name = r.method if fmt == "markdown" else tex_escape(r.method)
        if r.ours:
            name = f"**{name}**" if fmt == "markdown" else rf"\textbf{{{name}}}"
        rows.append((r.group, [name, *cells]))
    return rows


def _marker_legend(fmt: str) -> str:
    if fmt == "latex":
        return "Paper highlights: best (bold, dark), second-best (light)."
    return "Paper highlights: **best**, _second-best_."


def _ours_note(fmt: str) -> str:
    return ("Ours: success rate in % with its 95% Wilson interval and the number of episodes n; entries without a "
            "result are marked, and an average over fewer than all entries says which.")


def _render_benchmark_blocks(blocks: Sequence[tuple[BenchmarkTable, Mapping[str, Any] | None]], fmt: str,
                             ours_label: str, caption: str, label: str) -> str:
    _check_fmt(fmt)
    width = max(len(t.columns) for t, _ in blocks)
    notes = [n for t, _ in blocks for n in t.notes] + [_marker_legend(fmt), _ours_note(fmt)]
    if fmt == "markdown":
        lines = [f"### {caption}", ""]
        for t, results in blocks:
            header = [f"{t.title}: method", *t.columns]
            body = [cells for _, cells in _benchmark_rows(t, fmt)]
            body.append([f"**{ours_label}**", *ours_cells(t, results, fmt)])
            lines += _md_table(header, body, ["l"] + ["r"] * len(t.columns)) + [""]
        lines += [f"- {n}" for n in notes]
        return "\n".join(lines) + "\n"
    two = len(blocks) > 1
    cols = ("ll" if two else "l") + "c" * width
    ncol = len(cols)
    lines = [f"% {LATEX_PACKAGES}", r"\begin{table*}[t]" if two else r"\begin{table}[ht]", r"\centering",
             rf"\caption{{{tex_escape(caption)}}}", rf"\label{{{label}}}", r"\resizebox{\textwidth}{!}{%",
             rf"\begin{{tabular}}{{{cols}}}", r"\toprule"]
    for bi, (t, results) in enumerate(blocks):
        pad = [""] * (width - len(t.columns))
        head = [rf"\textbf{{{tex_escape(c)}}}" for c in t.columns] + pad
        if two:
            if bi == 0:
                lines.append(r"\textbf{Benchmark} & \textbf{Method} & " + rf"\multicolumn{{{width}}}{{c}}{{\textbf{{Success Rate (\%)}}}} \\")
                lines.append(rf"\cmidrule(lr){{1-{ncol}}}")
            else:
                lines.append(r"\midrule")
            lines.append(rf"\textbf{{{tex_escape(t.title)}}} & & " + " & ".join(head) + r" \\")
        else:
            lines.append(r"\textbf{Method} & " + " & ".join(head) + r" \\")
        lines.append(r"\midrule")
        prev_group = None
        lead = "& " if two else ""
        for group, cells in _benchmark_rows(t, fmt):
            if prev_group is not None and group != prev_group:
                lines.append(rf"\cmidrule(lr){{{2 if two else 1}-{ncol}}}" if two else r"\midrule")
            prev_group = group
            lines.append(lead + " & ".join(cells + pad) + r" \\")
        lines.append(r"\midrule")
        lines.append(lead + " & ".join([rf"\textit{{{tex_escape(ours_label)}}}", *ours_cells(t, results, fmt)] + pad) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}%", "}", r"\par\smallskip{\footnotesize " + tex_escape(" ".join(notes)) + "}",
              r"\end{table*}" if two else r"\end{table}"]
    return "\n".join(lines) + "\n"


def libero_table(results: Mapping[str, Any] | None = None, fmt: str = "markdown", ours_label: str = "Ours (this repo)") -> str:
    """LIBERO per suite. ``results``: ``{"spatial"|"object"|"goal"|"long" (or "libero_spatial", ...): results.json}``."""
    return _render_benchmark_blocks([(LIBERO, results)], fmt, ours_label, "LIBERO success rates (%)", "tab:ours_libero")


def simpler_table(results: Mapping[str, Any] | None = None, fmt: str = "markdown", ours_label: str = "Ours (this repo)") -> str:
    """SimplerEnv WidowX per task. ``results``: ``{"put_spoon"|"put_carrot"|"stack_block"|"put_eggplant": ...}``."""
    return _render_benchmark_blocks([(SIMPLER, results)], fmt, ours_label, "SimplerEnv (WidowX) success rates (%)",
                                    "tab:ours_simpler")


def benchmark_table(libero: Mapping[str, Any] | None = None, simpler: Mapping[str, Any] | None = None,
                    fmt: str = "markdown", ours_label: str = "Ours (this repo)") -> str:
    """The paper's Tab. benchmark_results: the LIBERO block above the SimplerEnv block."""
    return _render_benchmark_blocks([(LIBERO, libero), (SIMPLER, simpler)], fmt, ours_label,
                                    "Benchmark evaluation: LIBERO and SimplerEnv success rates (%)", "tab:ours_benchmark")


def libero_plus_table(results: Mapping[str, Any] | None = None, fmt: str = "markdown",
                      ours_label: str = "Ours (this repo)") -> str:
    """LIBERO-Plus per perturbation category (``camera``, ..., ``layout``; ``{"status": "assets missing"}``
    for a category that could not run); Total pools the episodes of the categories present."""
    return _render_benchmark_blocks([(LIBERO_PLUS, results)], fmt, ours_label, "LIBERO-Plus zero-shot success rates (%)",
                                    "tab:ours_libero_plus")


# ============================================================================ ablation tables
def _prop(value: bool | str, fmt: str) -> str:
    if isinstance(value, bool):
        if fmt == "latex":
            return r"\checkmark" if value else r"$\times$"
        return "✓" if value else "✗"
    return tex_escape(value) if fmt == "latex" else value


def _row_cells(summary: RowSummary | None, fmt: str, sim_enabled: bool) -> list[str]:
    """Our cells: success [CI], n, metric columns, seeds, status."""
    n_metrics = len(METRIC_COLUMNS)
    if summary is None or summary.status == NOT_RUN:
        return [NOT_RUN, "—", *[NOT_RUN] * n_metrics, "—", NOT_RUN]
    if summary.status == "failed":
        return ["failed", "—", *["—"] * n_metrics, f"0/{len(summary.seeds)}", "failed"]
    if summary.tally is not None:
        succ, n = format_tally(summary.tally, fmt, with_n=False), str(summary.tally.episodes)
    elif not sim_enabled:
        succ, n = NOT_EVALUATED, "—"
    else:
        failed = any("sim evaluation failed" in p for p in summary.problems)
        succ, n = ("eval failed" if failed else NOT_EVALUATED), "—"
    cells = [succ, n]
    for key, _, digits in METRIC_COLUMNS:
        if key in summary.metrics:
            mean, count = summary.metrics[key]
            cells.append(f"{mean:.{digits}f}" + ("" if count == len(summary.trained) else f" ({count} seeds)"))
        else:
            cells.append("—")
    seeds = f"{len(summary.trained)}/{len(summary.seeds)}"
    if sim_enabled and summary.tally is not None and len(summary.evaluated) != len(summary.trained):
        seeds += f" (sim {len(summary.evaluated)})"
    cells += [seeds, summary.status]
    return cells


def ablation_table(table: str | AblationTable, results: Mapping[str, Sequence[SeedResult]] | None = None,
                   fmt: str = "markdown", sim: str | None = "pick_cube", setting: str = "") -> str:
    """One ablation table: the paper's design properties and LIBERO number beside our pooled result.

    ``results``: row key or experiment name -> the :class:`SeedResult` of each seed (rows absent are
    "not run"). ``sim``: the sim our success rates come from (``None``: rows are "not evaluated").
    ``setting``: a short description of our setting (preset, steps, ...) for the caption.
    """
    _check_fmt(fmt)
    t = ABLATIONS[table] if isinstance(table, str) else table
    by_row: dict[str, RowSummary] = {}
    for name, seeds in (results or {}).items():
        by_row[t.row(name).key] = summarise_row(list(seeds))
    ours_what = f"Ours: {sim} success" if sim else "Ours: success"
    metric_heads = [h for _, h, _ in METRIC_COLUMNS]
    problems = [(r.label, p) for r in t.rows for p in (by_row[r.key].problems if r.key in by_row else [])]
    notes = []
    if t.note:
        notes.append(f"Paper: {t.note}")
    notes.append("Paper: LIBERO average success (%).")
    notes.append(
        ("Ours" + (f" ({setting})" if setting else "") + ": " +
         (f"{sim} success rate in % with its 95% Wilson interval, pooled over seeds (successes and episodes summed), "
          "n = episodes; " if sim else "no sim evaluation in this setting; ") +
         "Mask IoU / Action MSE: held-out validation (val/mask_iou, val/action_mse), mean over trained seeds "
         "(— where the run logs none, e.g. rows without an affordance head). "
         "Not comparable with the paper's LIBERO numbers."))
    if fmt == "markdown":
        header = [t.first_column, *t.properties, "LIBERO (paper)", f"{ours_what} % [95% CI]", "n",
                  *metric_heads, "seeds ok", "status"]
        body = []
        for r in t.rows:
            paper = f"**{r.libero:.1f}**" if r.ours else f"{r.libero:.1f}"
            label = f"**{r.label}**" if r.ours else r.label
            body.append([label, *[_prop(p, fmt) for p in r.properties], paper,
                         *_row_cells(by_row.get(r.key), fmt, sim is not None)])
        align = ["l"] + ["c"] * len(t.properties) + ["r", "r", "r"] + ["r"] * len(metric_heads) + ["c", "l"]
        lines = [f"### {t.title} (paper Tab. `{t.label}`)", ""] + _md_table(header, body, align) + [""]
        lines += [f"- {n}" for n in notes]
        lines += [f"- {label}: {_short(p)}" for label, p in problems]
        return "\n".join(lines) + "\n"
    n_props = len(t.properties)
    n_ours = 2 + len(metric_heads) + 2
    cols = "l " + "c" * n_props + " c " + "r" * (2 + len(metric_heads)) + "cl"
    first_ours = 2 + n_props + 1
    last = first_ours + n_ours - 1
    sim_head = tex_escape(f"Ours ({sim}" + (f", {setting}" if setting else "") + ")") if sim else tex_escape(
        "Ours" + (f" ({setting})" if setting else ""))
    lines = [f"% {LATEX_PACKAGES}", r"\begin{table}[ht]", r"\centering",
             rf"\caption{{\textbf{{{tex_escape(t.title)}}}: the paper's rows (Tab.~\ref{{{t.label}}}) and ours.}}",
             rf"\label{{tab:ours_{t.key}}}", r"\small", r"\resizebox{\linewidth}{!}{%", rf"\begin{{tabular}}{{{cols}}}",
             r"\toprule",
             rf"& \multicolumn{{{n_props}}}{{c}}{{\textit{{Design Properties}}}} & \textit{{Success Rate (\%)}} & "
             rf"\multicolumn{{{n_ours}}}{{c}}{{\textit{{{sim_head}}}}} \\",
             rf"\cmidrule(lr){{2-{1 + n_props}}}\cmidrule(lr){{{2 + n_props}-{2 + n_props}}}\cmidrule(lr){{{first_ours}-{last}}}",
             " & ".join([rf"\textbf{{{tex_escape(t.first_column)}}}", *[rf"\textbf{{{tex_escape(p)}}}" for p in t.properties],
                         r"\textbf{LIBERO}", r"\textbf{Success (\%) [95\% CI]}", r"\textbf{n}",
                         *[rf"\textbf{{{tex_escape(h)}}}" for h in metric_heads], r"\textbf{Seeds}",
                         r"\textbf{Status}"]) + r" \\",
             r"\midrule"]
    for r in t.rows:
        label = rf"\textbf{{{tex_escape(r.label)}}}" if r.ours else tex_escape(r.label)
        paper = rf"\textbf{{{r.libero:.1f}}}" if r.ours else f"{r.libero:.1f}"
        ours = _row_cells(by_row.get(r.key), fmt, sim is not None)
        ours = [c if c.startswith(r"\scriptsize") or "\\," in c else tex_escape(c) for c in ours]
        lines.append(" & ".join([label, *[_prop(p, fmt) for p in r.properties], paper, *ours]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}%", "}"]
    foot = " ".join(notes) + "".join(f" {label}: {_short(p)}." for label, p in problems)
    lines += [r"\par\smallskip{\footnotesize " + tex_escape(foot) + "}", r"\end{table}"]
    return "\n".join(lines) + "\n"


# ============================================================================ CLI
def _entries_from_results(path: str | Path) -> dict[str, Any]:
    """The benchmark entries of one ``results.json`` (or its folder): what ``affordvla.evaluate``
    stored under ``libero`` / ``simpler`` / ``libero_plus``."""
    import json

    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no results.json (a folder written by affordvla.evaluate, or the file)")
    data = json.loads(p.read_text())
    found = {k: data[k] for k in ("libero", "simpler", "libero_plus") if data.get(k)}
    if not found:
        raise ValueError(f"{p}: no LIBERO, SimplerEnv or LIBERO-Plus entries (sim={data.get('sim')!r}); "
                         "these tables come from sim=libero, sim=simpler_bridge and sim=libero_plus evaluations")
    return found


@dataclass
class TablesConfig:
    results: Any = cli.option(help="result folders or results.json files of affordvla.evaluate: one, or a list [A,B,...]")
    format: str = cli.option("markdown", "output format", choices=FORMATS)
    out: Optional[str] = cli.option(None, "also write the tables to this file (null: print only)")


def _tables(cfg: TablesConfig) -> int:
    paths = [str(x).strip() for x in cli.as_list(cfg.results) if str(x).strip()]
    if not paths:
        raise ConfigError("results= names no result folder (results=DIR or results=[DIR,...])")
    combined: dict[str, dict[str, Any]] = {}
    try:
        for path in paths:
            for bench, entries in _entries_from_results(path).items():
                into = combined.setdefault(bench, {})
                twice = set(into) & set(entries)
                if twice:
                    raise ValueError(f"{path}: {bench} entries {sorted(twice)} also come from an earlier results file")
                into.update(entries)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(str(exc)) from None
    parts = []
    if "libero" in combined or "simpler" in combined:
        parts.append(benchmark_table(combined.get("libero"), combined.get("simpler"), fmt=cfg.format))
    if "libero_plus" in combined:
        parts.append(libero_plus_table(combined["libero_plus"], fmt=cfg.format))
    text = "\n".join(parts)
    if cfg.out:
        atomic_write_text(Path(cfg.out), text)
    print(text)
    return 0


COMMAND = cli.Command("tables", TablesConfig,
                      """``python -m affordvla.tables results=[eval/libero,eval/bridge,eval/plus] [format=markdown|latex] [out=FILE]``:
    the paper's benchmark tables with our rows, from evaluation results (suites/tasks/categories
    from several result files are combined; one entry given twice is an error).""", body=_tables)
main = COMMAND.main


if __name__ == "__main__":
    raise SystemExit(main())
