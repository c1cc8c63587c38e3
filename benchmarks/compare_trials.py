"""Do two evaluation runs end their trials the same? (docs/evaluation.md, "Parallelism and reproducibility")

    python benchmarks/compare_trials.py results/rope_pulling/seed0/trials.csv RERUN/trials.csv [--method oracle]

Matches trials by (method, seed) and prints, per method, how many both files hold, how many end the same
(success, reached h*, episode length) and which seeds differ. Trials only one file holds are counted, not
compared.
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

FIELDS = ("success", "reached_h_star", "length")


def read_trials(path: Path) -> dict[tuple[str, int], dict[str, str]]:
    if not path.is_file():
        raise SystemExit(f"no trials file at {path}")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    missing = [k for k in ("method", "seed", *FIELDS) if rows and k not in rows[0]]
    if missing:
        raise SystemExit(f"{path}: not a trials file (no column {missing[0]!r})")
    try:
        return {(r["method"], int(r["seed"])): r for r in rows}
    except (TypeError, ValueError) as e:
        raise SystemExit(f"{path}: a row has no integer seed ({e})") from None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("first", type=Path)
    p.add_argument("second", type=Path)
    p.add_argument("--method", action="append", help="only these methods (repeatable); default: every method")
    a = p.parse_args()
    x, y = read_trials(a.first), read_trials(a.second)
    by_method: dict[str, list[tuple[int, bool]]] = defaultdict(list)
    only_one: dict[str, int] = defaultdict(int)
    for key in sorted(set(x) | set(y)):
        method, seed = key
        if a.method and method not in a.method:
            continue
        if key not in x or key not in y:
            only_one[method] += 1
            continue
        by_method[method].append((seed, all(x[key][f] == y[key][f] for f in FIELDS)))
    if not by_method and not only_one:
        raise SystemExit("no trials to compare (check --method)")
    print("| method | in both | same ending | differ (seeds) | in one file only |")
    print("| --- | --- | --- | --- | --- |")
    for method in sorted(set(by_method) | set(only_one)):
        rows = by_method.get(method, [])
        differ = [str(s) for s, same in rows if not same]
        same = len(rows) - len(differ)
        print(f"| {method} | {len(rows)} | {same} | {' '.join(differ) or '-'} | {only_one.get(method, 0)} |")


if __name__ == "__main__":
    main()
