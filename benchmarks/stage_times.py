"""Per-stage run times of the reported pipeline runs (BENCHMARKS.md "Results protocol") from committed files.

    python benchmarks/stage_times.py results

Reads every ``results/<task>/seed<k>/timings.json`` (each stage's own run time, from its cache marker, so a
run resumed across sessions still reports every stage) and ``results.json`` beside it (the evaluation's trial
count), and prints one markdown row per run: minutes per stage, the sum over stages, the wall time of the
pipeline call that finished the run (``total``; marked "resumed" when that call found some stages cached,
so it is not the whole run's wall time), and the evaluation's seconds per trial. The sum is CPU-side stage
time, not wall time: with ``jobs: 2`` independent stages overlap, and runs that shared the machine with other
jobs are slower; BENCHMARKS says which runs ran on a quiet machine.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from topovla_ms.pipeline import STAGE_NAMES as STAGES

SHORT = {"train_peek_vlm_dtrain": "peek_vlm_dt", "train_peek_vla_dtrain": "peek_vla_dt"}


def rows(root: Path) -> list[str]:
    files = sorted(root.glob("*/seed*/timings.json"), key=lambda p: (p.parent.parent.name, p.parent.name))
    if not files:
        raise SystemExit(f"{root} holds no <task>/seed<k>/timings.json")
    out = [
        "| task | seed | "
        + " | ".join(SHORT.get(s, s) for s in STAGES)
        + " | sum (min) | last call wall (min) | evaluate s / trial |",
        "| --- | --- |" + " --- |" * (len(STAGES) + 3),
    ]
    for f in files:
        t = json.loads(f.read_text())
        mins = [t[s]["seconds"] / 60 if s in t else None for s in STAGES]
        total = sum(m for m in mins if m is not None)
        res = f.parent / "results.json"
        n = len(json.loads(res.read_text())["trials"]) if res.is_file() else 0
        per_trial = f"{60 * mins[-1] / n:.1f}" if n and mins[-1] else "-"
        seed = re.sub(r"^seed", "", f.parent.name)
        cells = " | ".join("-" if m is None else f"{m:.1f}" for m in mins)
        resumed = any(not t[s].get("ran_in_this_call", True) for s in STAGES if s in t)
        wall = f"{t['total'] / 60:.0f}" + (" (resumed)" if resumed else "") if "total" in t else "-"
        out.append(f"| {f.parent.parent.name} | {seed} | {cells} | {total:.0f} | {wall} | {per_trial} |")
    return out


if __name__ == "__main__":
    print("\n".join(rows(Path(sys.argv[1] if len(sys.argv) > 1 else "results"))))
