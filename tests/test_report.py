import json

import pytest

from topovla_ms.report import TrialResult, load_trials, markdown_tables, summarize, wilson_interval, write_report


def test_wilson_interval_brackets_rate_and_handles_extremes():
    lo, hi = wilson_interval(8, 10)
    assert lo < 0.8 < hi and 0.0 <= lo and hi <= 1.0
    lo0, hi0 = wilson_interval(0, 10)
    assert lo0 == 0.0 and 0.0 < hi0 < 0.35
    lo1, hi1 = wilson_interval(10, 10)
    assert hi1 == 1.0 and 0.65 < lo1 < 1.0
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def _trials():
    ts = []
    for seed in range(10):
        mm = seed % 2 == 0
        ts.append(
            TrialResult(
                "base", "box_pickup", seed, success=not mm, mismatched_start=mm, reached_h_star=not mm, length=100
            )
        )
        ts.append(
            TrialResult(
                "ours",
                "box_pickup",
                seed,
                success=seed != 0,
                mismatched_start=mm,
                reached_h_star=True,
                length=120,
                hv_predictions=10,
                hv_correct_predictions=9,
            )
        )
    return ts


def test_summaries_and_tables(tmp_path):
    s = {m.method: m for m in summarize(_trials())}
    assert s["base"].success_rate == 0.5 and s["base"].correction_rate == 0.0
    assert s["ours"].success_rate == 0.9 and s["ours"].mismatched_success_rate == 0.8
    assert s["ours"].hv_accuracy == 0.9 and s["base"].hv_accuracy != s["base"].hv_accuracy
    md = markdown_tables(list(s.values()))
    assert "Table I" in md and "Box Pickup" in md and "| Ours | 90 [" in md
    paths = write_report(_trials(), tmp_path)
    assert all(p.exists() for p in paths.values())
    back = load_trials(paths["json"])
    assert back == _trials()
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_trials(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError):
        load_trials(tmp_path / "missing.json")
    assert json.loads(paths["json"].read_text())["summaries"][0]["task"] == "box_pickup"
