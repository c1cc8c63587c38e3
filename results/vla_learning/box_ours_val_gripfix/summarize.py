"""Counts of every eval_* folder here: `python summarize.py .` (the README's table)."""

import csv
import glob
import os
import sys


def count(rows: list[dict], key: str) -> int:
    return sum(r[key] == "True" for r in rows)


for d in sorted(glob.glob(os.path.join(sys.argv[1], "eval_*"))):
    path = os.path.join(d, "trials.csv")
    if not os.path.exists(path):
        continue
    with open(path) as f:
        rows = list(csv.DictReader(f))
    mis = [r for r in rows if r["mismatched_start"] == "True"]
    nom = [r for r in rows if r["mismatched_start"] != "True"]
    print(
        f"{os.path.basename(d)} n {len(rows)} | mismatched {len(mis)} success {count(mis, 'success')} "
        f"h* {count(mis, 'reached_h_star')} | nominal {len(nom)} success {count(nom, 'success')}"
    )
