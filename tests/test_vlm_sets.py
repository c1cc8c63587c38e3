"""Table II's held-out sets (sim): states along oracle rollouts through every subgoal, pi_base closed-loop
frames, domain randomization and Box Pickup's near-post states, sampled on a couple of test-split seeds."""

from __future__ import annotations

import json

import pytest
import torch

from topovla_ms import splits
from topovla_ms.data.format import Dataset
from topovla_ms.vlm_eval import run_sets

IMAGE = 32


class ZeroVLM:
    """Always predicts h^v = 0 and no waypoints: the per-class numbers below are then known exactly."""

    def predict_hv(self, rgb, instruction):
        return torch.zeros(rgb.shape[0], dtype=torch.long)

    def predict_waypoints(self, rgb, instruction, hv, h_star):
        return [torch.zeros(0, 2) for _ in range(rgb.shape[0])]


def _random_vla(path):
    from _learner_synthetic import save_random_vla

    save_random_vla(path, IMAGE)
    return path


def _episodes(folder):
    ds = Dataset(folder)
    return [ds.read(r) for r in ds.stored(success_only=False)]


@pytest.mark.sim
@pytest.mark.slow
def test_held_out_sets_sample_what_they_claim(tmp_path, one_thread):
    vla = _random_vla(tmp_path / "pi_base")
    sets = {
        "oracle": {"configurations": 3, "image_size": IMAGE, "action_noise": 0.0, "oracle_steps": 0},
        "near_post": {"configurations": 2, "image_size": IMAGE},
        "dr": {"configurations": 1, "image_size": IMAGE},
        "rollout": {"configurations": 1, "image_size": IMAGE, "max_steps": 12},
    }
    table = run_sets(
        ZeroVLM(),
        "box_pickup",
        tmp_path / "t2",
        split="test",
        reset={"configurations": 2, "image_size": IMAGE},
        sets=sets,
        policy=str(vla),
    )
    assert table["split"] == "test" and list(table["sets"]) == ["reset", "oracle", "near_post", "dr", "rollout"]
    for name, r in table["sets"].items():
        first = splits.first_seed("eval_vlm", "test", name)
        assert r["split"]["split"] == "test" and r["split"]["first_seed"] == first
        assert r["hv"]["per_class"], name  # reported per class
        # ZeroVLM: class 0 always right, class 1 always wrong
        assert all(c["accuracy"] == (1.0 if k == "0" else 0.0) for k, c in r["hv"]["per_class"].items())

    # oracle set: configuration i stops inside subgoal i mod S, seeds from the set's own sub-block
    eps = _episodes(tmp_path / "t2" / "oracle" / "configs")
    first = splits.first_seed("eval_vlm", "test", "oracle")
    assert [e.seed for e in eps] == [first, first + 1, first + 2]
    # configuration 0 starts mismatched (subgoals from retract), 1 and 2 nominal (from pre_grasp)
    assert [e.info["mismatch"] for e in eps] == [True, False, False]
    assert [e.info["subgoal"] for e in eps] == ["retract", "insert", "close"]
    assert eps[0].info["drive_steps"] == 0 and 0 < eps[1].info["drive_steps"] < eps[2].info["drive_steps"]

    # near_post: mismatched starts, within +-near_steps of the step where h^v changes, labelled by side
    for e in _episodes(tmp_path / "t2" / "near_post" / "configs"):
        sw, at = e.info["switch_step"], e.info["drive_steps"]
        assert e.info["mismatch"] is True and sw is not None and abs(at - sw) <= 4
        if bool(e.hv_valid[0]):
            assert int(e.hv[0]) == (1 if e.info["side"] == "before" else 0), e.info  # inside vs outside the gate

    # rollout: pi_base drove the env for t <= max_steps steps before the frame
    (ep,) = _episodes(tmp_path / "t2" / "rollout" / "configs")
    assert 0 <= ep.info["policy_steps"] <= 12
    # DR folder was sampled with domain randomization on
    manifest = json.loads((tmp_path / "t2" / "dr" / "configs" / "manifest.json").read_text())
    assert manifest["config"]["domain_randomization"] is True and manifest["config"]["mode"] == "subgoal"
    md = (tmp_path / "t2" / "table2.md").read_text()
    assert "split: test" in md and "near the post" in md and "h^v = 1" in md

    # the test split refuses seeds outside its block; val refuses seeds inside it
    with pytest.raises(ValueError, match="test"):
        run_sets(ZeroVLM(), "box_pickup", tmp_path / "bad", split="test", reset={"configurations": 1, "seed": 500_000})
    with pytest.raises(ValueError, match="overlap the test block"):
        run_sets(
            ZeroVLM(),
            "box_pickup",
            tmp_path / "bad",
            split="val",
            reset={"configurations": 1, "seed": splits.EVAL_VLM["test"][0]},
        )
