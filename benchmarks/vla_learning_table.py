"""The learning-curve table of BENCHMARKS.md ("VLA learning") from committed curve files.

    python benchmarks/vla_learning_table.py results/vla_learning

Reads every ``<run>/curve.json`` written by `bench_vla_learning.py` and prints one markdown row per
evaluated checkpoint: task, run, weights, demonstrations, optimizer steps, training minutes, successes /
trials on nominal starts with the 95 % Wilson interval, and the mean episode length.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def rows(root: Path) -> list[str]:
    out = ["| task | run | weights | demos | steps | train min | nominal success | 95 % CI | mean length |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for f in sorted(root.glob("*/curve.json")):
        d = json.loads(f.read_text())
        m = d["meta"]
        for p in sorted(d["points"], key=lambda p: (p["step"], p["variant"])):
            lo, hi = p["ci95"]
            mins = f"{p['train_s'] / 60:.1f}" if p.get("train_s") else "-"
            out.append(f"| {m['task']} | {f.parent.name} | {p['variant']} | {m.get('demonstrations', '?')} | {p['step']} | "
                       f"{mins} | {p['successes']}/{p['trials']} ({100 * p['success']:.0f} %) | "
                       f"[{100 * lo:.0f}, {100 * hi:.0f}] | {p.get('mean_length', float('nan')):.0f} |")
    return out


if __name__ == "__main__":
    print("\n".join(rows(Path(sys.argv[1] if len(sys.argv) > 1 else "results/vla_learning"))))
