#!/usr/bin/env python
"""``make gpu-rehearsal``: the GPU check's one call, rehearsed here end to end before a device is lent.

The device tool copies the working tree (tracked files and untracked files git does not ignore)
plus the carried ``.gpu-wheels`` to a machine whose ``python3`` holds torch 2.11, transformers 5.17,
lightning 2.6.6, peft, torchmetrics, msgpack and no hydra, omegaconf, deepspeed or websockets, and
runs ``bash tools/gpu/gpu_check.sh`` with an empty ``$OUT``. This script does the same here:

1. copies the tree as the tool does (``git ls-files --cached --others --exclude-standard``, plus
   ``.gpu-wheels``) into a temporary folder and checks it is under the 64 MiB a call carries;
2. runs ``bash tools/gpu/gpu_check.sh --smoke`` there with ``--python`` (the ``.venv-compat``
   interpreter: the lent machine's versions, CPU builds) first on ``PATH`` as ``python3``, a
   clean environment and an empty ``$OUT``;
3. checks what comes back: every section present and done, the JSON strict, the wall time
   (set-up included) under the smoke budget, and the GPU plan under 8 minutes;
4. rehearses the ways a call loses sections: the bundle not carried (only ``environment`` runs;
   every other section says what to carry; still a JSON), a bundle without deepspeed (the install
   goes on, the ZeRO-2 estimate says why it is missing, the rest runs), and a budget far under the
   plan (``cut_off``: the eager latency of both variants still comes back, every later section
   says why it did not run, the call ends on time).

Writes ``--out`` (default ``benchmarks/results/gpu-rehearsal``): ``rehearsal.json`` (per case: the
return code, wall time, per-section seconds and status) and each case's ``gpu-check`` folder.
Exit 0 only when every check holds.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "gpu"))
CARRY_LIMIT = 64 * 2**20
#: set-up (the bundle's install, the interpreter's start) in the smoke call on 2 cores
SMOKE_SETUP_S = 60
#: the cut_off case's budget: far under the plan
CUT_OFF_BUDGET_S = 45


def tree_files(root: Path) -> list[str]:
    """The files the device tool copies: tracked, and untracked but not ignored (that exist)."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                         capture_output=True, check=True).stdout.decode()
    return [f for f in out.split("\0") if f and (root / f).is_file()]


def copy_tree(root: Path, dest: Path, carry: list[str], drop: tuple[str, ...] = ()) -> int:
    """The working tree as the device receives it, at ``dest``; ``carry``: ignored paths that travel
    too (files matching ``drop`` under them are left out: a bundle missing a wheel). Returns bytes."""
    total = 0
    for f in tree_files(root):
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, dest / f, follow_symlinks=False)
        total += (root / f).stat().st_size
    for c in carry:
        src = root / c
        if not src.exists():
            raise SystemExit(f"rehearse: carried path {src} does not exist (make gpu-wheels builds .gpu-wheels)")
        for f in sorted(src.rglob("*")):
            if f.is_file() and not any(d in f.name for d in drop):
                rel = f.relative_to(root)
                (dest / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dest / rel)
                total += f.stat().st_size
    return total


def run_case(name: str, python: Path, work: Path, carry: list[str], args: list[str], drop: tuple[str, ...] = (),
             timeout_s: float = 900) -> dict:
    tree, out, tmp = work / name / "tree", work / name / "out", work / name / "tmp"
    for d in (tree, out, tmp):
        d.mkdir(parents=True)
    nbytes = copy_tree(ROOT, tree, carry, drop)
    # the lent machine: python3 on PATH holds torch; nothing of ours in the environment
    bindir = work / name / "bin"
    bindir.mkdir()
    wrapper = bindir / "python3"  # a script, not a link: a link to a venv's python leaves the venv
    wrapper.write_text(f'#!/bin/sh\nexec "{python}" "$@"\n')
    wrapper.chmod(0o755)
    env = {"PATH": f"{bindir}:/usr/local/bin:/usr/bin:/bin", "HOME": str(tmp), "TMPDIR": str(tmp), "OUT": str(out),
           "LANG": "C.UTF-8"}
    t0 = time.perf_counter()
    log = work / name / "call.log"
    with open(log, "wb") as fh:
        proc = subprocess.run(["bash", "tools/gpu/gpu_check.sh", *args], cwd=tree, env=env, stdout=fh,
                              stderr=subprocess.STDOUT, timeout=timeout_s)
    wall = time.perf_counter() - t0
    res_path = out / "gpu-check" / "gpu_check.json"
    case = {"case": name, "returncode": proc.returncode, "call_wall_s": round(wall, 1), "carried_mib": round(nbytes / 2**20, 2),
            "args": args, "log": str(log)}
    if not res_path.exists():
        case["problems"] = [f"no {res_path.relative_to(out)} came back"]
        return case
    text = res_path.read_text()

    def strict(c):
        raise ValueError(f"non-strict JSON constant {c}")

    result = json.loads(text, parse_constant=strict)
    setup = (out / "gpu-check" / "setup.txt")
    case.update(result=result, setup=setup.read_text().strip() if setup.exists() else None,
                sections={s: {"status": status(result.get(s)), "section_s": result.get(s, {}).get("section_s"),
                              "allowed_s": result.get(s, {}).get("allowed_s")} for s in result.get("sections", [])})
    return case


def status(s) -> str:
    if not isinstance(s, dict) or not s:
        return "missing"
    for key in ("timed_out", "error", "skipped"):
        if key in s:
            return key
    return "done"


def check_full(case: dict, sections: list[str]) -> list[str]:
    import gpu_check

    p = list(case.get("problems", []))
    r = case.get("result")
    if r is None:
        return p
    if case["returncode"] != 0:
        p.append(f"exit status {case['returncode']} (see {case['log']})")
    for s in sections:
        if case["sections"].get(s, {}).get("status") != "done":
            p.append(f"section {s}: {case['sections'].get(s, {}).get('status', 'missing')}: "
                     f"{str(r.get(s, {}).get('error') or r.get(s, {}).get('skipped') or r.get(s, {}).get('timed_out'))[-300:]}")
    budget = sum(gpu_check.SMOKE_PLAN_S.values()) + SMOKE_SETUP_S
    if case["call_wall_s"] > budget:
        p.append(f"the call took {case['call_wall_s']} s, over the smoke budget of {budget} s (plan + set-up)")
    if r.get("planned_total_gpu_s", 1e9) > 480:
        p.append(f"the GPU plan is {r.get('planned_total_gpu_s')} s, over 8 minutes")
    if gpu_check.PLANNED_TOTAL_S > 480:
        p.append(f"gpu_check.PLANNED_TOTAL_S = {gpu_check.PLANNED_TOTAL_S} s, over 8 minutes")
    env = r.get("environment", {})
    if env.get("bundle_missing"):
        p.append(f"bundle modules missing with the bundle carried: {env['bundle_missing']}")
    lat = r.get("latency", {})
    if "overhead_compiled" not in lat:  # the number the section exists for: both variants compiled
        p.append(f"no compiled overhead ratio: {lat.get('compiled_skipped') or lat.get('variants')}")
    if r.get("training", {}).get("zero2_estimate_gib_one_gpu") is None:
        p.append("no ZeRO-2 estimate with deepspeed carried")
    return p


def check_no_bundle(case: dict) -> list[str]:
    p = list(case.get("problems", []))
    r = case.get("result")
    if r is None:
        return p
    if case["returncode"] == 0:
        p.append("exit status 0 although the bundle was not carried")
    if case["sections"].get("environment", {}).get("status") != "done":
        p.append("the environment section did not run without the bundle")
    for s, v in case["sections"].items():
        if s != "environment" and (v["status"] != "skipped" or ".gpu-wheels" not in r[s]["skipped"]):
            p.append(f"section {s} without the bundle: {v['status']} (want skipped, naming .gpu-wheels)")
    if "gpu-wheels" not in r.get("environment", {}).get("bundle_error", ""):
        p.append("the environment section does not say the bundle is missing")
    return p


def check_no_deepspeed(case: dict) -> list[str]:
    p = list(case.get("problems", []))
    r = case.get("result")
    if r is None:
        return p
    env = r.get("environment", {})
    if "deepspeed" not in env.get("bundle_missing", []):
        p.append(f"deepspeed left out of the bundle, yet the environment says missing={env.get('bundle_missing')}")
    tr = r.get("training", {})
    if status(tr) != "done" or not any("samples_per_s" in x for x in tr.get("runs", [])):
        p.append(f"training without deepspeed: {status(tr)}")
    if "deepspeed" not in tr.get("zero2_estimate_skipped", ""):
        p.append("the ZeRO-2 estimate does not say deepspeed is missing")
    return p


def check_cut_off(case: dict) -> list[str]:
    """A budget far under the plan, as when the device call starts late: what comes back must still
    be a strict JSON with the most important numbers first (the eager latency of both variants)."""
    p = list(case.get("problems", []))
    r = case.get("result")
    if r is None:
        return p
    if case["returncode"] == 0:  # 45 s never fit the compile: the latency section is not done in full
        p.append("exit status 0 although the compiled latency was cut off")
    if "compiled_skipped" not in r.get("latency", {}):
        p.append("the cut-off latency section does not say why it did not compile")
    lat = r.get("latency", {})
    if not {"baseline", "full"} <= set(lat.get("variants", {})) or "overhead_eager" not in lat:
        p.append(f"the cut-off run lost the eager latency of both variants: {lat}")
    later = [s for s in r.get("sections", []) if s not in ("environment", "latency")]
    if not later or any(case["sections"][s]["status"] == "missing" for s in later):
        p.append("a later section is missing from the JSON instead of saying why it did not run")
    if case["call_wall_s"] > CUT_OFF_BUDGET_S + SMOKE_SETUP_S + 15:
        p.append(f"the cut-off call took {case['call_wall_s']} s for a {CUT_OFF_BUDGET_S} s budget")
    return p


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--python", type=Path, default=ROOT / ".venv-compat" / "bin" / "python",
                    help="the lent machine's stack here (tools/gpu/build_compat_venv.sh builds .venv-compat)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "gpu-rehearsal")
    ap.add_argument("--cases", nargs="+", default=["full", "no_bundle", "no_deepspeed", "cut_off"],
                    choices=["full", "no_bundle", "no_deepspeed", "cut_off"])
    args = ap.parse_args(argv)
    python = args.python if args.python.is_absolute() else (Path.cwd() / args.python)
    if not python.exists():
        print(f"rehearse: no interpreter {python} (tools/gpu/build_compat_venv.sh builds .venv-compat)", file=sys.stderr)
        return 2
    if not (ROOT / ".gpu-wheels" / "MANIFEST.txt").exists():
        print("rehearse: no .gpu-wheels/MANIFEST.txt (make gpu-wheels builds the bundle)", file=sys.stderr)
        return 2
    import gpu_check

    sections = list(gpu_check.SECTIONS)
    cases, problems = [], {}
    with tempfile.TemporaryDirectory(prefix="affordvla-rehearsal-") as tmp:
        work = Path(tmp)
        plan = {"full": ([".gpu-wheels"], ["--smoke"], (), check_full),
                "no_bundle": ([], ["--smoke"], (), check_no_bundle),
                "no_deepspeed": ([".gpu-wheels"], ["--smoke", "--only", "environment", "training"], ("deepspeed",),
                                 check_no_deepspeed),
                "cut_off": ([".gpu-wheels"], ["--smoke", "--budget-s", str(CUT_OFF_BUDGET_S)], (), check_cut_off)}
        for name in args.cases:
            carry, cargs, drop, check = plan[name]
            print(f"[rehearse] {name}: bash tools/gpu/gpu_check.sh {' '.join(cargs)} (carry {carry or 'nothing'}"
                  f"{', without ' + ', '.join(drop) if drop else ''})", flush=True)
            case = run_case(name, python, work, carry, cargs, drop)
            case["problems"] = (check_full(case, sections) if check is check_full else check(case))
            problems[name] = case["problems"]
            dest = args.out / name
            if dest.exists():
                shutil.rmtree(dest)
            shutil.copytree(work / name / "out", dest)
            shutil.copy2(case["log"], dest / "call.log")
            case["log"] = str(dest / "call.log")
            case.pop("result", None)
            cases.append(case)
            print(f"[rehearse] {name}: exit {case['returncode']}, {case['call_wall_s']} s, carried "
                  f"{case['carried_mib']} MiB; " + ", ".join(f"{s} {v['status']} {v['section_s']} s"
                                                            for s, v in case.get("sections", {}).items()), flush=True)
            for msg in case["problems"]:
                print(f"[rehearse]   PROBLEM: {msg}", flush=True)
            if case["carried_mib"] * 2**20 > CARRY_LIMIT:
                problems[name].append(f"{case['carried_mib']} MiB carried, over the 64 MiB limit")
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"python": str(args.python), "plan_gpu_s": gpu_check.PLAN_S, "setup_gpu_s": gpu_check.SETUP_S,
               "planned_total_gpu_s": gpu_check.PLANNED_TOTAL_S, "smoke_plan_s": gpu_check.SMOKE_PLAN_S,
               "smoke_budget_s": sum(gpu_check.SMOKE_PLAN_S.values()) + SMOKE_SETUP_S, "cases": cases}
    (args.out / "rehearsal.json").write_text(json.dumps(summary, indent=1))
    bad = {k: v for k, v in problems.items() if v}
    print(f"[rehearse] {'PASSED' if not bad else 'FAILED'}: " + ", ".join(
        f"{k} {'ok' if not v else str(len(v)) + ' problem(s)'}" for k, v in problems.items()), flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
