"""`topovla tables`: Tables I and II and the mismatched-start table from fixture result folders."""

from __future__ import annotations

import json

import pytest

from topovla_ms import splits
from topovla_ms.report import TrialResult, wilson_interval, write_report
from topovla_ms.tables import collect, compose, write_readme

# successes out of 10 per pipeline seed (0, 1, 2); Box Pickup: seeds 0..9, the even ones mismatched
BOX = {"base": [2, 3, 4], "ours": [6, 7, 8]}
ROPE = {"base": [5, 5, 5], "ours": [4, 5, 6]}


def _write_seed(root, task, k, successes: dict[str, int], split="test", mismatched=True):
    first = splits.first_seed("evaluate", split)
    trials = []
    for method, s in successes.items():
        for i in range(10):
            mm = mismatched and i % 2 == 0
            # successes fill the nominal starts first, then the mismatched ones
            order = [j for j in range(10) if not (mismatched and j % 2 == 0)] + [
                j for j in range(10) if mismatched and j % 2 == 0
            ]
            trials.append(
                TrialResult(
                    method,
                    task,
                    first + i,
                    success=i in order[:s],
                    mismatched_start=mm,
                    reached_h_star=(not mm) or method == "ours",
                    length=50,
                )
            )
    meta = splits.describe("evaluate", split, first, 10)
    write_report(trials, root / task / f"seed{k}", meta=meta)


EXTENDED = "extended recipe: D_train + simulator-labelled configurations"
PAPER = "paper recipe: D_train only"


def _table2(root, task, k, correct: int, class1_correct: int, label=EXTENDED, name="table2.json"):
    table = {
        "split": "test",
        "task": task,
        "label": label,
        "sets": {
            "reset": {
                "hv": {
                    "correct": correct,
                    "n": 20,
                    "per_class": {
                        "0": {"correct": correct - class1_correct, "n": 10},
                        "1": {"correct": class1_correct, "n": 10},
                    },
                }
            },
            "near_post": {
                "hv": {"correct": 5, "n": 10, "per_class": {"0": {"correct": 5, "n": 5}, "1": {"correct": 0, "n": 5}}}
            },
        },
    }
    (root / task / f"seed{k}" / name).write_text(json.dumps(table))


@pytest.fixture
def results(tmp_path):
    root = tmp_path / "results"
    for k in range(3):
        _write_seed(root, "box_pickup", k, {m: v[k] for m, v in BOX.items()})
        _write_seed(root, "rope_pulling", k, {m: v[k] for m, v in ROPE.items()}, mismatched=False)
        _table2(root, "box_pickup", k, correct=15 + k, class1_correct=5 + k)
    return root


def test_tables_mean_spread_and_pooled_wilson(results):
    md, data = compose(results)
    # Table I: rows methods, columns tasks in the paper's order (Rope, then Box)
    assert md.startswith("**Table I.")
    head = next(line for line in md.splitlines() if line.startswith("| Method |"))
    assert head.index("Rope Pulling") < head.index("Box Pickup")
    lo, hi = wilson_interval(21, 30)  # ours on Box Pickup: 6 + 7 + 8 of 30
    assert "| Ours | 50 ± 10 [" in md  # Rope: 40, 50, 60 -> mean 50, sd 10
    assert f"70 ± 10 [{100 * lo:.0f}, {100 * hi:.0f}] 3x10" in md
    assert "| Base policy | 50 ± 0 [" in md  # 5, 5, 5 of 10: no spread
    box = data["box_pickup"]["success"]["ours"]
    assert box["per_seed"] == [0.6, 0.7, 0.8] and box["pooled"] == {"k": 21, "n": 30, "ci95": [lo, hi]}
    assert abs(box["spread"] - 0.1) < 1e-9 and abs(box["mean"] - 0.7) < 1e-9
    assert "test split, pipeline seeds [0, 1, 2], 10 evaluation seeds from 2000000" in md
    # the mismatched-start table is its own, correctly named table, for tasks with mismatched starts only
    assert "**Mismatched starts (h^v_0 != h*)" in md and "Table III." not in md
    assert "the paper's Table III is its hardware experiment" in md and "Rope Pulling: task success" not in md
    # ours: successes fill nominal starts first: 6, 7, 8 of 10 -> 1, 2, 3 of 5 mismatched; corrected 5/5
    mm = data["box_pickup"]["mismatched_success"]["ours"]
    assert mm["per_seed"] == [0.2, 0.4, 0.6] and data["box_pickup"]["correction"]["ours"]["pooled"]["k"] == 15
    # Table II per set and per class, split and recipe stated
    t2 = data["box_pickup"]["table2"][EXTENDED]
    assert t2["reset"]["all"]["per_seed"] == [0.75, 0.8, 0.85] and t2["reset"]["h^v = 1"]["pooled"]["k"] == 18
    assert "Table II." in md and "near the post" in md and "Box Pickup: test split" in md and EXTENDED in md


def test_table_two_keeps_each_vlm_recipe_apart(results):
    # the paper's recipe (D_train only) next to the pipeline's extended one, on two of the three seeds
    for k in range(2):
        _table2(results, "box_pickup", k, correct=10, class1_correct=1, label=PAPER, name="table2_paper.json")
    md, data = compose(results)
    paper = data["box_pickup"]["table2"][PAPER]["reset"]
    assert paper["all"]["per_seed"] == [0.5, 0.5] and paper["h^v = 1"]["pooled"] == {
        "k": 2,
        "n": 20,
        "ci95": list(wilson_interval(2, 20)),
    }
    assert data["box_pickup"]["table2"][EXTENDED]["reset"]["all"]["seeds"] == 3  # untouched by the other file
    rows = [line for line in md.splitlines() if line.startswith("| Box Pickup |")]
    assert any("| paper recipe | reset states | 50 ± 0 [" in r and "2x20" in r for r in rows)
    assert any("| extended recipe | reset states | 80 ± 5 [" in r for r in rows)
    assert PAPER in md and EXTENDED in md
    (results / "box_pickup" / "seed0" / "table2_paper.json").write_text('{"split": "test"}')
    with pytest.raises(ValueError, match="not a Table II file"):
        collect(results)


def test_tables_refuse_mixed_splits_and_bad_files(results, tmp_path):
    _write_seed(results, "box_pickup", 3, {"base": 1}, split="val")
    with pytest.raises(ValueError, match="different splits"):
        collect(results)
    (results / "box_pickup" / "seed3" / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a results file"):
        collect(results)
    (results / "box_pickup" / "seed3" / "results.json").unlink()
    with pytest.raises(FileNotFoundError, match="no results.json"):
        collect(results)
    # a trials.csv that disagrees with its results.json is caught
    import shutil

    shutil.rmtree(results / "box_pickup" / "seed3")
    csv = results / "box_pickup" / "seed0" / "trials.csv"
    csv.write_text("\n".join(csv.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(ValueError, match="trials.csv has 19 trials"):
        collect(results)
    with pytest.raises(ValueError, match="no <task>/seed<k>/"):
        collect(tmp_path)


def test_tables_command(results, tmp_path, capsys):
    from topovla_ms.cli import main

    assert main(["tables", str(results), "--json", str(tmp_path / "t.json"), "--out", str(tmp_path / "t.md")]) == 0
    printed = capsys.readouterr().out
    assert "Table I." in printed and "Table II." in printed
    assert (tmp_path / "t.md").read_text() == printed
    assert json.loads((tmp_path / "t.json").read_text())["box_pickup"]["split"] == "test"


def test_paper_reference_columns_and_readme_block(results, tmp_path):
    from topovla_ms.cli import main
    from topovla_ms.tables import README_BEGIN, README_END

    md, _ = compose(results)
    # the paper's numbers stand beside ours on the same metric, pi0 / pi0.5; none for our extra methods
    assert "| Method | Rope Pulling | paper (pi0 / pi0.5) | Box Pickup | paper (pi0 / pi0.5) |" in md
    assert next(r for r in md.splitlines() if r.startswith("| Ours |")).endswith("| 84 / 82 |")
    assert "| extended recipe | reset states |" in md and md.count("| 92 / 92 |") == 1  # reset states only
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{README_BEGIN}\nstale numbers\n{README_END}\n\nafter\n")
    assert main(["tables", str(results), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n\n") and text.endswith("\n\nafter\n") and "stale" not in text
    assert md in text
    readme.write_text("no block here\n")
    with pytest.raises(ValueError, match="no '<!-- topovla tables: begin"):
        write_readme(readme, md)
    assert main(["tables", str(results), "--readme", str(readme)]) == 2  # named in one line, nothing written
    assert readme.read_text() == "no block here\n"


def test_readme_tables_are_the_committed_results():
    """README's reported tables are `topovla tables results/` of the committed files, not a hand copy."""
    from pathlib import Path

    from topovla_ms.tables import README_BEGIN, README_END, readme_block

    repo = Path(__file__).resolve().parents[1]
    text = (repo / "README.md").read_text()
    i, j = text.index(README_BEGIN), text.index(README_END) + len(README_END)
    md, _ = compose(repo / "results")
    assert text[i:j] == readme_block(md), "README is stale: run `topovla tables results/ --readme README.md`"
