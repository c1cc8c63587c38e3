"""The evaluator's num_envs > 1 path on the CPU: ManiSkill's CPU vector env (gymnasium AsyncVectorEnv over
CPUGymWrapper, one process per env) against the real Box Pickup task, two envs, a few steps."""

from __future__ import annotations

import json

import pytest
import torch

pytestmark = pytest.mark.sim

IMAGE = 32


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    from _learner_synthetic import save_random_vla

    from topovla_ms.learners.vla.processor import Processor
    from topovla_ms.learners.vlm.configuration_native import NativeVLMConfig
    from topovla_ms.learners.vlm.modeling_native import NativeVLM
    from topovla_ms.tasks import TopoBoxPickupEnv

    root = tmp_path_factory.mktemp("ckpts")
    save_random_vla(root / "vla", IMAGE)
    instructions = [TopoBoxPickupEnv.instruction]
    vlm = NativeVLM(
        NativeVLMConfig(
            image_size=IMAGE, encoder_channels=(16, 32), dim=32, heads=2, depth=1, waypoint_depth=1, max_waypoints=4
        )
    )
    vlm.save_pretrained(root / "vlm")
    Processor(IMAGE, instructions).save_pretrained(root / "vlm")
    return {"vla": str(root / "vla"), "vlm": str(root / "vlm")}


def test_cpu_vector_env_evaluates_real_trials(ckpts, tmp_path):
    from topovla_ms import evaluate as ev
    from topovla_ms.evaluate import EvalConfig, MethodSpec, evaluate
    from topovla_ms.vector_env import CPUVectorTaskEnv

    cfg = EvalConfig(
        task="box_pickup",
        trials=2,
        seed=7,
        max_steps=10,
        image_size=IMAGE,
        videos=0,
        num_envs=2,
        sim_backend="physx_cpu",
        mismatch_prob=0.5,
    )
    # the batch's starts are the seeded single-env starts, state for state
    single = ev.make_env(EvalConfig(task="box_pickup", max_steps=10, image_size=IMAGE, mismatch_prob=0.5))
    want_state, want_hv = [], []
    try:
        for s in (7, 8):
            _, info = single.reset(seed=s)
            want_state.append(single.unwrapped.robot_state()[0])
            want_hv.append(int(info["hv"][0]))
    finally:
        single.close()
    env = ev.make_env(cfg, num_envs=2)
    try:
        assert isinstance(env, CPUVectorTaskEnv) and env.unwrapped.num_envs == 2
        _, info = env.reset(seed=[7, 8])
        assert info["hv"].tolist() == want_hv and info["success"].shape == (2,)
        torch.testing.assert_close(env.unwrapped.robot_state(), torch.stack(want_state))
        rgb = env.unwrapped.render_scene_rgb()
        assert rgb.shape == (2, IMAGE, IMAGE, 3) and rgb.dtype == torch.uint8 and rgb.float().std() > 1
        _, _, term, trunc, info = env.step(torch.zeros(2, 14))
        assert info["hv_valid"].shape == (2,) and not bool(term.any())
        assert ev.episode_horizon(env) == 10
    finally:
        env.close()

    methods = [MethodSpec("base", vla=ckpts["vla"]), MethodSpec("ours", vla=ckpts["vla"], vlm=ckpts["vlm"])]
    evaluate(cfg, methods, tmp_path, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert sorted((r["method"], r["seed"]) for r in rows) == [("base", 7), ("base", 8), ("ours", 7), ("ours", 8)]
    for r in rows:
        assert r["mismatched_start"] == (want_hv[r["seed"] - 7] != 0) and r["length"] == 10
        assert r["timing"]["steps"] == 10
        if r["method"] == "ours":
            assert r["hv_predictions"] >= 1


def test_cpu_vector_env_config_checks():
    from topovla_ms.evaluate import EvalConfig, MethodSpec, evaluate

    with pytest.raises(ValueError, match="use workers=1"):
        EvalConfig(task="box_pickup", num_envs=2, workers=2, sim_backend="physx_cpu")
    with pytest.raises(ValueError, match="oracle reads the simulator"):
        evaluate(
            EvalConfig(task="box_pickup", trials=1, num_envs=2, sim_backend="physx_cpu"),
            [MethodSpec("oracle")],
            "/nonexistent/never-written",
            progress=False,
        )
