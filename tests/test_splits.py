"""Seed splits: the val / test blocks are disjoint from every other env-seed range in use, the shipped presets
stay inside their blocks for every pipeline seed, and a run cannot mislabel its split."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import pytest

from topovla_ms import splits
from topovla_ms.pipeline import build_stages, resolve_config, validate_stages

ROOT = Path(__file__).resolve().parents[1]
PRESETS = sorted([*ROOT.glob("configs/pipeline/*.yaml"), ROOT / "configs/quickstart.yaml", ROOT / "configs/tiny.yaml"])


def test_declared_ranges_are_pairwise_disjoint():
    ranges = splits.all_ranges()
    assert {
        "evaluate/val",
        "evaluate/test",
        "eval_vlm/val",
        "eval_vlm/test",
        "collect",
        "augment",
        "hv_configurations",
    } <= {r[0] for r in ranges}
    for (a, lo1, hi1), (b, lo2, hi2) in itertools.combinations(ranges, 2):
        assert hi1 <= lo2 or hi2 <= lo1, f"{a} [{lo1}, {hi1}) overlaps {b} [{lo2}, {hi2})"
    # every pipeline seed's training blocks fit their block and never meet another pipeline seed's
    for stage in ("collect", "augment", "hv_configurations"):
        lo, hi = splits.block_of(stage)
        stride = splits.PIPELINE_STRIDE[stage]
        starts = [splits.shifted(stage, lo, k, stride) for k in range(splits.MAX_PIPELINE_SEEDS)]
        assert starts[0] == lo and starts[-1] + stride <= hi
    # the Table II sets' sub-blocks fit inside each split's VLM block
    for split in splits.SPLITS:
        lo, hi = splits.EVAL_VLM[split]
        assert splits.first_seed("eval_vlm", split, splits.VLM_SETS[-1]) + splits.VLM_SET_WIDTH <= hi


def _in_block(name: str, lo: int, hi: int, block: tuple[int, int]):
    assert block[0] <= lo and hi <= block[1], f"{name}: seeds [{lo}, {hi}) outside their block {block}"


@pytest.mark.parametrize("path", [str(p.relative_to(ROOT)) for p in PRESETS])
def test_shipped_presets_stay_in_their_blocks_for_every_pipeline_seed(path):
    from topovla_ms.config import load_config
    from topovla_ms.evaluate import EvalConfig

    cfg = resolve_config(ROOT / path, base_dir=ROOT)
    seen: dict[str, list[tuple[int, int]]] = {}
    for k in (0, 1, 2, splits.MAX_PIPELINE_SEEDS - 1):
        stages = {s.name: s.section for s in build_stages({**cfg, "seed": k})}
        for stage in ("collect", "augment"):
            lo, hi = splits.pipeline_block(stage, stages[stage])
            _in_block(f"{path} seed {k} {stage}", lo, hi, splits.block_of(stage))
            seen.setdefault(stage, []).append((lo, hi))
        hv = stages.get("train_vlm", {}).get("hv_configurations")
        if hv:
            lo, hi = splits.pipeline_block("hv_configurations", hv)
            _in_block(f"{path} seed {k} hv_configurations", lo, hi, splits.HV_CONFIGURATIONS_BLOCK)
            seen.setdefault("hv", []).append((lo, hi))
        if k:  # other initialisations: every training's seed moves with the pipeline seed
            assert all(stages[n]["train"]["seed"] == k for n in stages if n.startswith("train_")), path
        ev = dict(stages["evaluate"])
        ev.pop("methods")
        e = load_config(EvalConfig, ev)
        _in_block(f"{path} evaluate", e.seed, e.seed + e.trials, splits.EVALUATE[e.split])
        if "eval_vlm" in stages:
            s = stages["eval_vlm"]
            split = s.get("split", "val")
            seed = s.get("seed", splits.first_seed("eval_vlm", split))
            _in_block(f"{path} eval_vlm", seed, seed + s.get("configurations", 100), splits.EVAL_VLM[split])
            for name, over in (s.get("sets") or {}).items():
                first = splits.first_seed("eval_vlm", split, name)
                assert over.get("configurations", 100) <= splits.VLM_SET_WIDTH
                _in_block(
                    f"{path} eval_vlm {name}", first, first + over.get("configurations", 100), splits.EVAL_VLM[split]
                )
    for stage, blocks in seen.items():  # pipeline seeds never share an episode or configuration
        for (lo1, hi1), (lo2, hi2) in itertools.combinations(blocks, 2):
            assert hi1 <= lo2 or hi2 <= lo1, (path, stage, blocks)


def test_reported_presets_run_on_the_test_split():
    for task in ("box_pickup", "cable_threading", "rope_pulling"):
        cfg = resolve_config(ROOT / f"configs/pipeline/{task}.yaml", base_dir=ROOT)
        assert cfg["evaluate"]["split"] == "test" and cfg["eval_vlm"]["split"] == "test"
        assert "seed" not in cfg["evaluate"] and cfg["evaluate"]["trials"] >= 50
        assert {"base", "peek", "peek-train", "ours", "ours-noprompt", "ours-gt", "oracle"} == set(
            cfg["evaluate"]["methods"]
        )
        # one VLA recipe per preset: every VLA training reads the same preset file
        vla = {cfg[n]["policy"] for n in ("train_base", "train_vla", "train_peek_vla", "train_peek_vla_dtrain")}
        assert vla == {"native_vla"}
        text = (ROOT / f"configs/pipeline/{task}.yaml").read_text()
        assert text.count("configs/vla/") == 1 and "&vla_recipe" in text
    box = resolve_config(ROOT / "configs/pipeline/box_pickup.yaml", base_dir=ROOT)
    assert box["evaluate"]["mismatch_prob"] == 0.5 and "near_post" in box["eval_vlm"]["sets"]


@pytest.mark.parametrize(
    "path", sorted(p.name for p in (ROOT / "configs/pipeline").glob("*.yaml")) + ["quickstart", "tiny"]
)
def test_every_shipped_pipeline_config_passes_the_pre_run_check(path):
    """The check a run makes before any stage starts, on every shipped config and pipeline seed: a preset
    naming a method or key the code does not know fails here, not after an hour of collection."""
    file = ROOT / (f"configs/{path}.yaml" if path in ("quickstart", "tiny") else f"configs/pipeline/{path}")
    for seed in (0, 1, 2):
        cfg = resolve_config(file, base_dir=ROOT)
        cfg["seed"] = seed
        validate_stages(build_stages(cfg))


def test_code_defaults_and_seed_literals_lie_in_declared_ranges():
    from topovla_ms.augment import AugmentConfig
    from topovla_ms.collect import CollectConfig
    from topovla_ms.evaluate import EvalConfig
    from topovla_ms.vlm_eval import HELDOUT_SEED

    assert CollectConfig.seed == splits.COLLECT_BLOCK[0] and AugmentConfig.seed == splits.AUGMENT_BLOCK[0]
    assert EvalConfig(trials=3).seed == splits.EVALUATE["val"][0]
    assert EvalConfig(trials=3, split="test").seed == splits.EVALUATE["test"][0]
    assert HELDOUT_SEED == splits.first_seed("eval_vlm", "val")
    # grep: every seed-like literal in the package and the presets falls into a declared range
    ranges = splits.all_ranges()
    pattern = re.compile(r"seed[A-Za-z_]*\"?\)?\s*(?::|=|,)\s*([0-9][0-9_]*)")
    files = [*(ROOT / "topovla_ms").glob("*.py"), *(ROOT / "configs").glob("**/*.yaml")]
    found = 0
    for f in files:
        if f.name == "splits.py":
            continue
        for m in pattern.finditer(f.read_text()):
            v = int(m.group(1).replace("_", ""))
            found += 1
            assert any(lo <= v < hi for _, lo, hi in ranges), f"{f.name}: seed literal {v} is in no declared range"
    assert found >= 10


def test_a_split_cannot_be_mislabelled():
    from topovla_ms.evaluate import EvalConfig

    t_lo, t_hi = splits.EVALUATE["test"]
    with pytest.raises(ValueError, match="overlap the test block"):
        EvalConfig(trials=5, seed=t_lo - 2)  # val (the default) touching the test block
    with pytest.raises(ValueError, match="needs seeds in"):
        EvalConfig(trials=5, split="test", seed=100_000)
    with pytest.raises(ValueError, match="needs seeds in"):
        EvalConfig(trials=5, split="test", seed=t_hi - 2)
    with pytest.raises(ValueError, match="unknown split"):
        EvalConfig(trials=5, split="train")
    assert splits.split_of("evaluate", 100_000, 50) == "val" and splits.split_of("evaluate", 7, 2) == "custom"
    with pytest.raises(ValueError, match="pipeline seed"):
        splits.apply_pipeline_seed("collect", {"episodes": 1}, splits.MAX_PIPELINE_SEEDS)
    with pytest.raises(ValueError, match="exceed the block stride"):
        splits.apply_pipeline_seed("collect", {"episodes": 1001}, 0)
    # pipeline seed 0 leaves sections (and so the cache keys of existing runs) as they are
    sec = {"train": {"steps": 3}, "hv_configurations": {"configurations": 5}}
    assert splits.apply_pipeline_seed("train_vlm", sec, 0) == sec
    assert splits.apply_pipeline_seed("train_vlm", sec, 2)["hv_configurations"]["seed"] == 320_000
