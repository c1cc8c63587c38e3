"""How fast a VLA regains h* on mismatched starts, and how long its successes take (issue 13).

For each results.json / trials.csv given (an evaluate output folder or a committed run), per method:
mismatched starts, how many regain h*, the median policy-update step at which h^v first equals h*,
how many succeed, and the range of their episode lengths.

    python results/vla_learning/correction_speed.py results/box_pickup/seed*/ \
        results/vla_learning/box_finetune_stats/seed*/eval_mis_widened
"""

from __future__ import annotations

import csv
import statistics
import sys
from pathlib import Path


def rows(folder: Path) -> list[dict]:
    with open(folder / "trials.csv") as f:
        return list(csv.DictReader(f))


def summary(trials: list[dict]) -> dict:
    mis = [r for r in trials if r["mismatched_start"] == "True"]
    first = []
    for r in mis:
        if r["reached_h_star"] != "True":
            continue
        hv, steps, h_star = r["hv_true"].split(), r["update_steps"].split(), r["h_star"]
        i = next((i for i, h in enumerate(hv) if h == h_star), None)
        if i is not None:
            first.append(int(steps[i]))
    won = sorted(int(r["length"]) for r in mis if r["success"] == "True")
    return {
        "mismatched": len(mis),
        "h* at an update": len(first),
        "median step to h*": statistics.median(first) if first else None,
        "lifted": len(won),
        "success lengths": f"{won[0]}-{won[-1]}" if won else "-",
    }


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    for arg in argv:
        folder = Path(arg)
        trials = rows(folder)
        for method in dict.fromkeys(r["method"] for r in trials):
            s = summary([r for r in trials if r["method"] == method])
            if s["mismatched"]:
                print(f"{folder} | {method} | " + " | ".join(f"{k} {v}" for k, v in s.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
