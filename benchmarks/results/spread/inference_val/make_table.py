"""The inference-setting screen of issue 20 on 50 validation episodes (seed=2000000) per checkpoint
of results/spread/quickstart_ema: one row per setting, one column per run, then mean and minimum.
Run from the repository root after the evaluations (benchmarks/README.md has the commands)."""
import json
import statistics
from pathlib import Path

RUNS = [(k, s) for k in ("threads1", "threads1_avx2") for s in (0, 1, 2)]
ROWS = [  # (setting, folder of <kernel>-seed<s>/results.json)
    ("num_steps=4 noise_scale=1.0 (the recipe)", "runs/horizon_val/es8"),
    ("num_steps=8", "runs/nsteps_val/ns8"),
    ("noise_scale=0.5", "runs/nscale_val/s0.5"),
    ("noise_scale=0.25", "runs/nscale_val/noise_scale-0.25"),
    ("noise_scale=0.0", "runs/nscale_val/s0.0"),
    ("num_steps=16", "runs/nscale_val/num_steps-16"),
    ("noise_scale=0.5 num_steps=8", "runs/nscale_val/noise_scale-0.5_num_steps-8"),
    ("noise_scale=0.5 num_steps=16", "runs/nscale_val/noise_scale-0.5_num_steps-16"),
]
out, lines = [], ["| setting | " + " | ".join(f"{k} s{s}" for k, s in RUNS) + " | mean | min |",
                  "|---|" + "---:|" * (len(RUNS) + 2)]
for name, folder in ROWS:
    rates = []
    for k, s in RUNS:
        p = Path(folder) / f"{k}-seed{s}" / "results.json"
        rates.append(json.loads(p.read_text())["success_rate"] if p.is_file() else None)
    ok = [r for r in rates if r is not None]
    row = {"setting": name, "folder": folder, "rates": dict(zip([f"{k}-seed{s}" for k, s in RUNS], rates)),
           "mean": statistics.fmean(ok) if ok else None, "min": min(ok) if ok else None, "runs": len(ok)}
    out.append(row)
    cells = " | ".join("-" if r is None else f"{100 * r:.0f}%" for r in rates)
    lines.append(f"| {name} | {cells} | " + (f"**{100 * row['mean']:.1f}%** | {100 * row['min']:.0f}%" if ok else "- | -") + " |")
here = Path(__file__).parent
(here / "inference_val.json").write_text(json.dumps(out, indent=1))
(here / "inference_val.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
