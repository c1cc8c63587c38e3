"""The whole pipeline on the tiny preset: every stage runs, the report exists, and caching/resume work."""

import json
from pathlib import Path

import pytest
import yaml

from topovla_ms.pipeline import build_stages, resolve_config, run_pipeline

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "tiny.yaml"


def _tiny(**changes):
    cfg = yaml.safe_load(TINY.read_text())
    for dotted, value in changes.items():
        node = cfg
        *path, last = dotted.split(".")
        for p in path:
            node = node[p]
        node[last] = value
    return cfg


def test_config_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError):
        resolve_config(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match="unknown pipeline config keys"):
        resolve_config({"colect": {}}, base_dir=ROOT)
    with pytest.raises(ValueError, match="need the stages"):
        build_stages(resolve_config({"collect": {"episodes": 1}, "evaluate": {"methods": ["ours"]}}, base_dir=ROOT))
    (tmp_path / "bad.yaml").write_text("collect: [1, 2")
    with pytest.raises(ValueError, match="not valid YAML"):
        resolve_config(tmp_path / "bad.yaml")


def test_presets_are_inlined_so_preset_edits_change_keys():
    cfg = resolve_config(TINY, base_dir=ROOT)
    assert cfg["train_vla"]["policy"] == "native_vla" and "preset" not in cfg["train_vla"]
    assert cfg["train_vla"]["model"]["chunk_size"] == 10  # from configs/vla/quickstart.yaml
    a = {s.name: s for s in build_stages(cfg)}
    cfg2 = resolve_config(_tiny(**{"train_vla.train.steps": 5}), base_dir=ROOT)
    b = {s.name: s for s in build_stages(cfg2)}
    assert a["train_vla"].section != b["train_vla"].section and a["collect"].section == b["collect"].section


@pytest.mark.sim
@pytest.mark.slow
def test_tiny_pipeline_end_to_end_deterministic_then_cached_then_partial_rerun(tmp_path):
    cwd = ROOT  # presets are relative to the repository root
    import os

    old = os.getcwd()
    os.chdir(cwd)
    try:
        out = tmp_path / "run"
        outcomes = run_pipeline(_tiny(), out_dir=out)
        names = [o.name for o in outcomes]
        assert names == [
            "collect",
            "train_base",
            "augment",
            "train_vlm",
            "train_vla",
            "train_peek_vlm",
            "train_peek_vla",
            "evaluate",
        ]
        assert not any(o.skipped for o in outcomes)
        results = json.loads((out / "results.json").read_text())
        methods = {t["method"] for t in results["trials"]}
        assert methods == {"base", "peek", "ours"}
        assert (out / "report.md").read_text().startswith("**Table I")
        assert (out / "success.png").stat().st_size > 0
        assert list((out / "evaluate" / "videos").glob("*.mp4"))
        aug = json.loads((out / "augment" / "_stage.json").read_text())["summary"]
        assert aug["corrections"] >= 1, aug  # a mismatched start was corrected to h*
        vlm = json.loads((out / "train_vlm" / "_stage.json").read_text())["summary"]
        assert vlm["hv_configurations"] == 2 and (out / "train_vlm" / "hv_configs" / "manifest.json").is_file()
        saved = json.loads(next((out / "train_vlm" / "checkpoints").glob("step_*/train_config.json")).read_text())
        assert saved["dataset"]["hv_frames"] >= 2 and saved["dataset"]["hv_frames_share"] == 0.25
        assert saved["data"]["balance"] == "hv"
        # everything cached on a re-run
        again = run_pipeline(_tiny(), out_dir=out)
        assert all(o.skipped for o in again)
        # determinism: the same config and seed, a second fresh run in another folder, the same results.json
        # (one more tiny run instead of two: the first one is this test's)
        twin = run_pipeline(_tiny(), out_dir=tmp_path / "twin")
        assert not any(o.skipped for o in twin)
        first, second = ((d / "results.json").read_text() for d in (out, tmp_path / "twin"))
        assert json.loads(first)["split"] == "val" and json.loads(first)["first_seed"] == 100_000
        assert first == second  # byte for byte (results.json holds no wall times; video paths are relative)
        assert (out / "trials.csv").read_text() == (tmp_path / "twin" / "trials.csv").read_text()
        # a change to the evaluation re-runs only the evaluation
        third = run_pipeline(_tiny(**{"evaluate.videos": 0}), out_dir=out)
        assert [o.name for o in third if not o.skipped] == ["evaluate"]
    finally:
        os.chdir(old)


@pytest.mark.parametrize(
    "path",
    sorted(
        str(p.relative_to(ROOT))
        for p in [*ROOT.glob("configs/pipeline/*.yaml"), ROOT / "configs/quickstart.yaml", ROOT / "configs/tiny.yaml"]
    ),
)
def test_every_shipped_pipeline_preset_resolves_into_valid_stage_configs(path):
    """A typo in a shipped preset must fail here, not an hour into a run."""
    from topovla_ms.augment import AugmentConfig
    from topovla_ms.collect import CollectConfig
    from topovla_ms.config import build, load_config
    from topovla_ms.evaluate import EvalConfig
    from topovla_ms.learners.factory import make_config
    from topovla_ms.learners.train import TrainConfig
    from topovla_ms.pipeline import check_section

    cfg = resolve_config(ROOT / path, base_dir=ROOT)
    stages = {s.name: s.section for s in build_stages(cfg)}
    load_config(CollectConfig, stages["collect"])
    load_config(AugmentConfig, stages["augment"])
    for name in (
        "train_base",
        "train_vla",
        "train_vlm",
        "train_peek_vlm",
        "train_peek_vla",
        "train_peek_vlm_dtrain",
        "train_peek_vla_dtrain",
    ):
        if name in stages:
            make_config(stages[name]["policy"], stages[name]["model"])
            build(TrainConfig, stages[name]["train"], "train")
            check_section(name, stages[name])  # the whole section: TrainRunConfig + the stage's own keys
    if "train_vlm" in stages:
        from topovla_ms.train_vlm import check_data_section

        check_data_section(stages["train_vlm"].get("data", {}))
    ev = dict(stages["evaluate"])
    ev.pop("methods")
    load_config(EvalConfig, ev)


def test_timings_keep_each_stage_s_own_run_time_when_a_later_call_finds_it_cached(tmp_path):
    """A resumed pipeline's timings.json reports what every stage cost when it ran, not 0 for the cached."""
    import json as _json

    from topovla_ms.pipeline import write_timings
    from topovla_ms.stages import MARKER, StageOutcome

    outcomes = []
    for name, secs, skipped in (("collect", 240.0, True), ("evaluate", 972.5, False)):
        d = tmp_path / name
        d.mkdir()
        (d / MARKER).write_text(_json.dumps({"stage": name, "status": "done", "seconds": secs}))
        outcomes.append(StageOutcome(name, d, "k", skipped, 0.0 if skipped else secs))
    t = write_timings(tmp_path, outcomes, 980.0)
    assert t["collect"] == {"seconds": 240.0, "ran_in_this_call": False, "skipped": True}
    assert t["evaluate"]["ran_in_this_call"] and t["total_stage_seconds"] == 1212.5 and t["total"] == 980.0
    assert _json.loads((tmp_path / "timings.json").read_text()) == t
