"""`topovla tables results/`: Tables I and II in the paper's layout from committed result files.

Reads `results/<task>/seed<k>/results.json` (and checks `trials.csv` beside it) for Table I and the
mismatched-start table, and `results/<task>/seed<k>/table2*.json` for Table II: `table2.json` is the
pipeline's `eval_vlm` output, `table2_<name>.json` the same stage for another VLM recipe of that run (e.g.
`table2_paper.json`, the VLM trained on D_train only); rows are grouped by the recipe each file states.
A cell is the mean over pipeline seeds, the spread (sample standard deviation over seeds, `±`), and the 95%
Wilson interval of all seeds' trials pooled, with the counts: `47 ± 5 [41, 53] 3x50`. All pipeline seeds of
a task must be on the same split and the same evaluation seeds; the split is printed.
Simulator-free: only the small files are needed.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topovla_ms.report import METHOD_LABELS, TASK_LABELS, wilson_interval

TASK_ORDER = ("rope_pulling", "cable_threading", "box_pickup")  # the paper's column order
SEED_DIR = re.compile(r"^seed(\d+)$")

# The paper's numbers beside ours, as the reference on the same metric: (pi0, pi0.5) backbones.
# Table I, task success (%); the paper does not say which data its PEEK VLA was trained on, so its PEEK
# figure stands beside both of our PEEK rows.
PAPER_TABLE_ONE = {
    "rope_pulling": {"base": (70, 52), "peek": (54, 50), "peek-train": (54, 50), "ours": (66, 64)},
    "cable_threading": {"base": (49, 47), "peek": (13, 20), "peek-train": (13, 20), "ours": (71, 77)},
    "box_pickup": {"base": (31, 45), "peek": (57, 66), "peek-train": (57, 66), "ours": (84, 82)},
}
# Table II: h^v accuracy (%) on "100 randomly sampled unseen configurations per task", our reset-state set.
PAPER_TABLE_TWO = {"cable_threading": {"reset": (74, 76)}, "box_pickup": {"reset": (92, 92)}}
README_BEGIN = "<!-- topovla tables: begin (written by `topovla tables results/ --readme README.md`) -->"
README_END = "<!-- topovla tables: end -->"


def _paper(ref: tuple[int, int] | None) -> str:
    return f"{ref[0]} / {ref[1]}" if ref else "-"


@dataclass
class Cell:
    """One metric over pipeline seeds: per-seed (successes, trials)."""

    counts: list[tuple[int, int]] = field(default_factory=list)

    def add(self, k: int, n: int) -> None:
        self.counts.append((int(k), int(n)))

    @property
    def rates(self) -> list[float]:
        return [k / n for k, n in self.counts if n]

    def mean(self) -> float:
        r = self.rates
        return sum(r) / len(r) if r else float("nan")

    def spread(self) -> float:
        r = self.rates
        if len(r) < 2:
            return float("nan")
        m = sum(r) / len(r)
        return math.sqrt(sum((x - m) ** 2 for x in r) / (len(r) - 1))

    def pooled(self) -> tuple[int, int, tuple[float, float]]:
        k = sum(c[0] for c in self.counts)
        n = sum(c[1] for c in self.counts)
        return k, n, wilson_interval(k, n)

    def to_dict(self) -> dict:
        k, n, ci = self.pooled()
        return {
            "mean": self.mean(),
            "spread": self.spread(),
            "seeds": len(self.rates),
            "per_seed": self.rates,
            "pooled": {"k": k, "n": n, "ci95": list(ci)},
        }

    def text(self) -> str:
        if not self.rates:
            return "-"
        k, n, (lo, hi) = self.pooled()
        ns = sorted({c[1] for c in self.counts if c[1]})
        count = f"{len(self.rates)}x{ns[0]}" if len(ns) == 1 else f"{n} over {len(self.rates)} seeds"
        sd = self.spread()
        spread = f" ± {100 * sd:.0f}" if sd == sd else ""
        return f"{100 * self.mean():.0f}{spread} [{100 * lo:.0f}, {100 * hi:.0f}] {count}"


def _seed_dirs(task_dir: Path) -> list[tuple[int, Path]]:
    out = [(int(m.group(1)), p) for p in task_dir.iterdir() if p.is_dir() and (m := SEED_DIR.match(p.name))]
    return sorted(out)


def _load_results(seed_dir: Path) -> dict:
    path = seed_dir / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{seed_dir}: no results.json")
    try:
        data = json.loads(path.read_text())
        trials = data["trials"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a results file written by topovla: {e}") from e
    csv_path = seed_dir / "trials.csv"
    if csv_path.is_file():  # the audit file must agree with the summary it sits beside
        with open(csv_path, newline="") as f:
            rows = list(csv.DictReader(f))
        if len(rows) != len(trials):
            raise ValueError(f"{csv_path} has {len(rows)} trials but {path} has {len(trials)}")
    return data


def collect(root: str | Path) -> dict:
    """Everything under `root`: per task, its split, evaluation seeds, pipeline seeds and the cells."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no results folder {root}")
    tasks = sorted(
        (p for p in root.iterdir() if p.is_dir() and _seed_dirs(p)),
        key=lambda p: (TASK_ORDER.index(p.name) if p.name in TASK_ORDER else len(TASK_ORDER), p.name),
    )
    if not tasks:
        raise ValueError(f"{root} holds no <task>/seed<k>/ folders")
    out: dict[str, Any] = {}
    for task_dir in tasks:
        task = task_dir.name
        entry: dict[str, Any] = {
            "pipeline_seeds": [],
            "split": None,
            "eval_seeds": None,
            "methods": [],
            "success": {},
            "mismatched_success": {},
            "correction": {},
            "table2": {},  # recipe label -> set -> column -> Cell
            "table2_split": None,
        }
        for k, seed_dir in _seed_dirs(task_dir):
            data = _load_results(seed_dir)
            split = data.get("split", "unknown")
            trials = data["trials"]
            seeds = sorted({t["seed"] for t in trials})
            if entry["split"] is None:
                entry["split"], entry["eval_seeds"] = split, seeds
            elif split != entry["split"]:
                raise ValueError(
                    f"{task}: pipeline seeds on different splits ({entry['split']} vs {split} in {seed_dir})"
                )
            elif seeds != entry["eval_seeds"]:
                raise ValueError(f"{task}: {seed_dir} was evaluated on other seeds than the first pipeline seed")
            entry["pipeline_seeds"].append(k)
            for method in dict.fromkeys(t["method"] for t in trials):
                if method not in entry["methods"]:
                    entry["methods"].append(method)
                ts = [t for t in trials if t["method"] == method]
                mm = [t for t in ts if t["mismatched_start"]]
                entry["success"].setdefault(method, Cell()).add(sum(t["success"] for t in ts), len(ts))
                if mm:
                    entry["mismatched_success"].setdefault(method, Cell()).add(sum(t["success"] for t in mm), len(mm))
                    entry["correction"].setdefault(method, Cell()).add(sum(t["reached_h_star"] for t in mm), len(mm))
            for t2 in sorted(seed_dir.glob("table2*.json")):
                _add_table2(entry, task, t2)
        order = list(METHOD_LABELS)
        entry["methods"].sort(key=lambda m: order.index(m) if m in order else len(order))
        out[task] = entry
    return out


def _add_table2(entry: dict, task: str, path: Path) -> None:
    try:
        table = json.loads(path.read_text())
        label = table.get("label") or "unlabelled recipe"
        counts = {
            name: [("all", r["hv"]["correct"], r["hv"]["n"])]
            + [(f"h^v = {c}", pc["correct"], pc["n"]) for c, pc in r["hv"]["per_class"].items()]
            for name, r in table["sets"].items()
        }
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path} is not a Table II file written by topovla eval-vlm: {e}") from e
    if entry["table2_split"] not in (None, table.get("split")):
        raise ValueError(f"{task}: Table II files on different splits ({path})")
    entry["table2_split"] = table.get("split")
    recipe = entry["table2"].setdefault(label, {})
    for name, cols in counts.items():  # parsed whole first: a corrupt file adds nothing
        row = recipe.setdefault(name, {})
        for col, k, n in cols:
            row.setdefault(col, Cell()).add(k, n)


def _recipe_name(label: str) -> str:
    """The table cell for a recipe label: its name before the colon ("paper recipe", "extended recipe")."""
    return label.split(":", 1)[0]


def _splits_line(data: dict, key: str = "split") -> str:
    parts = [
        f"{TASK_LABELS.get(t, t)}: {e[key]} split, pipeline seeds {e['pipeline_seeds']}"
        + (
            f", {len(e['eval_seeds'])} evaluation seeds from {e['eval_seeds'][0]}"
            if key == "split" and e["eval_seeds"]
            else ""
        )
        for t, e in data.items()
        if e.get(key)
    ]
    return "; ".join(parts) + "."


def table_one(data: dict) -> str:
    """Table I: task success (%), rows = methods, columns = tasks (the paper's layout)."""
    tasks = list(data)
    methods = list(dict.fromkeys(m for e in data.values() for m in e["methods"]))
    lines = [
        "**Table I. Task success (%) in simulation: mean ± sd over pipeline seeds [pooled 95% Wilson CI] "
        "seeds x trials**",
        "",
        _splits_line(data),
        "",
        "| Method | " + " | ".join(f"{TASK_LABELS.get(t, t)} | paper (pi0 / pi0.5)" for t in tasks) + " |",
        "|---|" + "---|---|" * len(tasks),
    ]
    for m in methods:
        cells = []
        for t in tasks:
            cells += [data[t]["success"].get(m, Cell()).text(), _paper(PAPER_TABLE_ONE.get(t, {}).get(m))]
        lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_mismatched(data: dict) -> str:
    """Task success and h^v-correction success on mismatched starts (h^v_0 != h*), per task that has them.
    Not the paper's Table III (its hardware experiment)."""
    tasks = [t for t, e in data.items() if e["mismatched_success"]]
    if not tasks:
        return ""
    methods = list(dict.fromkeys(m for t in tasks for m in data[t]["methods"]))
    head = " | ".join(f"{TASK_LABELS.get(t, t)}: task success | {TASK_LABELS.get(t, t)}: h^v corrected" for t in tasks)
    lines = [
        "**Mismatched starts (h^v_0 != h*): task success and h^v-correction success (%), mean ± sd "
        "[pooled 95% Wilson CI] seeds x mismatched trials** (a table of this project; the paper's Table III "
        "is its hardware experiment)",
        "",
        f"| Method | {head} |",
        "|---|" + "---|---|" * len(tasks),
    ]
    for m in methods:
        cells = []
        for t in tasks:
            cells += [data[t]["mismatched_success"].get(m, Cell()).text(), data[t]["correction"].get(m, Cell()).text()]
        lines.append(f"| {METHOD_LABELS.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_two(data: dict) -> str:
    """Table II: VLM h^v accuracy (%), rows = task x VLM recipe x held-out set, columns = all / per true class."""
    from topovla_ms.vlm_eval import SET_LABELS

    tasks = [t for t, e in data.items() if e["table2"]]
    if not tasks:
        return ""
    rows = [
        (t, label, name, row) for t in tasks for label, sets in data[t]["table2"].items() for name, row in sets.items()
    ]
    classes = sorted({c for *_, row in rows for c in row if c != "all"}, key=lambda c: int(c.split("=")[1]))
    labels = list(dict.fromkeys(label for _, label, *_ in rows))
    lines = [
        "**Table II. VLM h^v accuracy (%) on held-out sets: mean ± sd over pipeline seeds [pooled 95% Wilson CI] "
        "seeds x frames**",
        "",
        "; ".join(f"{TASK_LABELS.get(t, t)}: {data[t]['table2_split']} split" for t in tasks)
        + ". Recipes: "
        + "; ".join(labels)
        + ".",
        "",
        "| Task | VLM recipe | Set | all | " + " | ".join(classes) + " | paper, 100 unseen (pi0 / pi0.5) |",
        "|---|---|---|---|" + "---|" * len(classes) + "---|",
    ]
    for t, label, name, row in rows:
        lines.append(
            f"| {TASK_LABELS.get(t, t)} | {_recipe_name(label)} | {SET_LABELS.get(name, name)} | {row['all'].text()} | "
            + " | ".join(row.get(c, Cell()).text() for c in classes)
            + f" | {_paper(PAPER_TABLE_TWO.get(t, {}).get(name))} |"
        )
    return "\n".join(lines) + "\n"


def compose(root: str | Path) -> tuple[str, dict]:
    """(markdown of all tables, the same numbers as JSON-able data)."""
    data = collect(root)
    md = "\n".join(x for x in (table_one(data), table_mismatched(data), table_two(data)) if x)
    as_json = {
        t: {
            k: (
                {m: c.to_dict() for m, c in v.items()}
                if k in ("success", "mismatched_success", "correction")
                else {
                    label: {s: {c: cell.to_dict() for c, cell in row.items()} for s, row in sets.items()}
                    for label, sets in v.items()
                }
                if k == "table2"
                else v
            )
            for k, v in e.items()
        }
        for t, e in data.items()
    }
    return md, as_json


def readme_block(md: str) -> str:
    """The README's tables section as `--readme` writes it: the composed tables between two markers."""
    return f"{README_BEGIN}\n\n{md}\n{README_END}"


def write_readme(path: str | Path, md: str) -> None:
    """Replace the marked block of `path` with `md`, so the README's numbers are the results files' numbers."""
    path = Path(path)
    text = path.read_text()
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i:
        raise ValueError(f"{path} has no '{README_BEGIN}' ... '{README_END}' block to write the tables into")
    tmp = path.with_name(path.name + ".partial")  # a crash mid-write leaves the README as it was
    tmp.write_text(text[:i] + readme_block(md) + text[j + len(README_END) :])
    os.replace(tmp, path)


def add_arguments(p: argparse.ArgumentParser) -> None:
    # the one command without --config / --set: the tables have no settings, only where to read and write
    p.epilog = (
        "No --config / --set: the tables have no settings to configure, only the results folder to read "
        "(each run's settings are in its own pipeline_config.yaml) and the files to write."
    )
    p.add_argument("root", nargs="?", default="results", help="results folder: <task>/seed<k>/ (default: %(default)s)")
    p.add_argument("--json", help="also write the numbers as JSON to this file")
    p.add_argument("--out", help="also write the markdown to this file")
    p.add_argument("--readme", help="also write the markdown into this file's marked tables block (README.md)")


def run(args: argparse.Namespace) -> int:
    md, as_json = compose(args.root)
    print(md, end="")
    if args.out:
        Path(args.out).write_text(md)
    if args.json:
        Path(args.json).write_text(json.dumps(as_json, indent=2, default=lambda x: None))
    if args.readme:
        write_readme(args.readme, md)
    return 0
