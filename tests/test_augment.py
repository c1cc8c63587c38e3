"""Algorithm 1 on the real tasks: corrections reach h*, the continuation fallback reaches the subgoal,
and the driver's output folder loads with the dataset loader."""

import json

import numpy as np
import pytest
import torch

from topovla_ms import augment as A
from topovla_ms.planning.controllers import gripper_commands

pytestmark = pytest.mark.sim


def _cfg(tmp_path, **kw):
    base = dict(
        task="box_pickup",
        out=str(tmp_path / "aug"),
        episodes=1,
        num_candidates=2,
        num_random_candidates=0,
        image_size=(96, 96),
        progress=False,
        rrt={"time_limit_s": 60.0, "max_iters": 150},
    )
    base.update(kw)
    return A.AugmentConfig(**base)


@pytest.fixture(scope="module")
def box_env():
    env = A.make_env(A.AugmentConfig(task="box_pickup", image_size=(96, 96), progress=False))
    yield env
    env.close()


def test_mismatched_box_pickup_state_is_corrected(box_env, tmp_path):
    cfg = _cfg(tmp_path, num_candidates=1)  # one task-informed candidate: outside the right post
    env = box_env
    _, info = env.reset(seed=5, options={"mismatch": True})
    assert A._hv(info) == 1  # right arm through the gate
    start = A.snapshot(env)
    # the oracle's first commands: the left gripper closes at once; the right one, which must detour
    # around its post, stays open until it is back in front of the gate -- though both fingers are open now
    grip = A.held_gripper_commands(env, None)
    assert grip.tolist() == [-1.0, 1.0]
    assert (env.unwrapped.robot_state()[0, [7, 16]] > 0.03).all()
    assert gripper_commands(env).tolist() == [[1.0, 1.0]]  # the fingers' own state: both open
    gen = torch.Generator().manual_seed(0)
    seg = A.correct_signature(env, cfg, start, h_star=0, gen=gen, gripper=grip)
    assert seg is not None, "no candidate corrected h^v"
    acts = torch.stack([a.reshape(-1) for a in seg.actions])
    assert (acts[:, list(A.GRIPPER_DIMS)] == grip).all()  # held through the correction
    assert A._hv(env.unwrapped.evaluate()) == 1  # the search left the state untouched
    ep = A.record_segment(
        env,
        seg,
        start,
        cfg,
        source="correction",
        h_star=0,
        goal_ok=lambda inf: A._hv_ok(inf, 0),
        episode_info={"test": True},
    )
    assert ep is not None
    assert ep.source == "correction" and ep.hv[0] == 1 and ep.hv[-1] == 0 and ep.is_success
    assert (ep.prompt_kind[:-1] == 1).all() and (ep.waypoints_len[:-1] >= 1).all()
    assert np.isfinite(ep.waypoints).all() and (ep.waypoints >= 0).all() and (ep.waypoints <= 1).all()


def test_corrections_depend_on_the_seed_not_the_clock(box_env, tmp_path, monkeypatch):
    """With the default iteration-bounded planner, a correction is a function of the state and the seed:
    the same twice, and the same when the planner's clock runs 40x fast (a heavily loaded machine), where
    a clock-bounded planner with a (here 0.2 s) limit gives up."""
    from types import SimpleNamespace

    import topovla_ms.planning.rrt as rrt

    cfg = _cfg(tmp_path, num_candidates=1, rrt={})  # AugmentConfig's own planner defaults
    env = box_env
    env.reset(seed=5, options={"mismatch": True})
    start = A.snapshot(env)

    def correct(c=cfg):
        A.restore(env, start)
        seg = A.correct_signature(env, c, start, h_star=0, gen=torch.Generator().manual_seed(3))
        return None if seg is None else torch.stack(seg.actions)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        first, again = correct(), correct()
        real = rrt.time.perf_counter
        monkeypatch.setattr(rrt, "time", SimpleNamespace(perf_counter=lambda: 40.0 * real()))
        loaded = correct()
        clock_bounded = correct(_cfg(tmp_path, num_candidates=1, rrt={"time_limit_s": 0.2, "max_iters": 3000}))
    finally:
        torch.set_num_threads(threads)
    assert first is not None and torch.equal(first, again) and torch.equal(first, loaded)
    assert clock_bounded is None  # a clock-bounded planner's outcome is the machine's load's


def _fallback_continuation(env, cfg, monkeypatch):
    """ContinueTask from a nominal start with a base policy that does nothing (it never reaches the
    subgoal, so the IK fallback must), recorded as the driver records it: (segment, episode)."""
    env.reset(seed=7, options={"mismatch": False})
    x_plus = A.snapshot(env)
    base = A.BasePolicy(cfg, env, torch.Generator().manual_seed(0))
    monkeypatch.setattr(A.BasePolicy, "action", lambda self, env: torch.zeros(1, 14))
    outcome, seg = A.continue_task(env, cfg, base, x_plus, h_star=0)
    assert outcome == "fallback" and seg is not None
    goal, _ = A.continuation_goal(env, seg, 0)
    ep = A.record_segment(env, seg, x_plus, cfg, source="continuation", h_star=0, goal_ok=goal, episode_info={})
    assert ep is not None and ep.is_success and ep.source == "continuation"
    return seg, ep


def test_continuation_fallback_reaches_subgoal(box_env, tmp_path, monkeypatch):
    seg, ep = _fallback_continuation(box_env, _cfg(tmp_path, continue_steps=70), monkeypatch)
    assert seg.prompt_steps is None
    assert (ep.prompt_kind[:-1] == 2).all() and (ep.hv == 0).all()


def test_continuation_to_the_end_lifts_with_both_arms(box_env, tmp_path, monkeypatch):
    """continue_to=end: the fallback to the next subgoal (prompted), then the oracle through insert, close
    and lift with both arms (unprompted frames); the episode ends with the box lifted."""
    cfg = _cfg(tmp_path, continue_steps=70, continue_to="end")
    seg, ep = _fallback_continuation(box_env, cfg, monkeypatch)
    assert 0 < seg.prompt_steps < len(seg.actions) and seg.final_info["success"].all()
    n = seg.prompt_steps
    assert (ep.prompt_kind[:n] == 2).all() and (ep.prompt_kind[n:-1] == 0).all() and (ep.waypoints_len[n:] == 0).all()
    tcp = torch.as_tensor(ep.state[:, 18:21]), torch.as_tensor(ep.state[:, 25:28])  # left, right TCP xyz
    for p in tcp:  # both arms go in and up together past the subgoal
        assert float(p[-1, 2] - p[n, 2]) > 0.05
    # a tail that does not end in the task's success is not kept
    monkeypatch.setattr(A, "_hv_ok", lambda info, h: False)
    assert A._oracle_tail(box_env, cfg, seg, 0) is None
    with pytest.raises(ValueError, match="continue_to"):
        A.AugmentConfig(continue_to="goal")


@pytest.mark.slow
def test_driver_output_loads(tmp_path):
    from topovla_ms.data.loader import LoaderConfig, build_replay_buffer

    cfg = _cfg(
        tmp_path,
        mismatch_prob=1.0,
        perturb_every=100,
        max_steps=1,
        perturb_std=0.01,
        num_candidates=1,
        continue_steps=25,
    )
    counts = A.run_augment(cfg)
    assert counts["instances"] == 1 and counts["perturbations"] == 1
    # a mismatched start perturbed by ~1 cm stays mismatched, and the correction is found and stored
    assert counts["mismatches"] == 1 and counts["corrections"] == 1 and counts["stored"] >= 1
    prog = json.loads((tmp_path / "aug" / "augment_progress.json").read_text())
    assert prog["done"] == [0]
    # resuming does no work and reports the same counts
    again = A.run_augment(A.AugmentConfig(**{**cfg.__dict__, "resume": True}))
    assert again["perturbations"] == counts["perturbations"] and again["stored"] == counts["stored"]
    buf, info = build_replay_buffer([cfg.out], LoaderConfig(chunk_size=4, image_size=(96, 96), batch_size=2))
    batch = buf.sample()
    assert batch["rgb"].shape == (2, 96, 96, 3)
    assert set(batch["prompt_kind"].tolist()) <= {0, 1, 2}
    assert (batch["hv"] >= 0).all()


def test_hold_rotation_correction_keeps_the_wrist(box_env, tmp_path):
    """correction_rotation=hold: the corrected arm's TCP ends (and stays) at its starting orientation."""
    from topovla_ms.planning.oracle import quat_angle

    cfg = _cfg(tmp_path, num_candidates=1, correction_rotation="hold")
    env = box_env
    env.reset(seed=5, options={"mismatch": True})
    start = A.snapshot(env)
    q_start = env.unwrapped.ee_poses()[0, 1, 3:].cpu()
    angles = []
    seg = A.correct_signature(
        env, cfg, start, h_star=0, gen=torch.Generator().manual_seed(0), gripper=A.held_gripper_commands(env, None)
    )
    assert seg is not None, "no orientation-holding candidate corrected h^v"
    A.restore(env, start)
    for a in seg.actions:
        _, _, _, _, info = env.step(a.reshape(1, -1))
        angles.append(float(quat_angle(env.unwrapped.ee_poses()[0, 1, 3:].cpu(), q_start)))
    assert A._hv(info) == 0 and max(angles) < 0.2, max(angles)
    with pytest.raises(ValueError, match="correction_rotation"):
        A.AugmentConfig(correction_rotation="free")


def test_idle_arm_subgoal_moves_the_other_arm_toward_its_pre_grasp(box_env, tmp_path):
    """idle_arm=subgoal: while the right arm goes around its post, the left one heads for its pre-grasp at
    the oracle's speed (the oracle's own mismatched-start behaviour); idle_arm=hold keeps it still."""
    from topovla_ms.planning.oracle import CartesianControllerConfig

    env = box_env
    env.reset(seed=5, options={"mismatch": True})
    start = A.snapshot(env)
    target = A._subgoal_tracker(env)[2][0, 0, :3].cpu()  # the left arm's target: its pre-grasp
    left0 = env.unwrapped.ee_poses()[0, 0, :3].cpu()
    moved = {}
    for mode in ("hold", "subgoal"):
        cfg = _cfg(tmp_path, num_candidates=1, idle_arm=mode)
        seg = A.correct_signature(
            env, cfg, start, h_star=0, gen=torch.Generator().manual_seed(0), gripper=A.held_gripper_commands(env, None)
        )
        assert seg is not None, mode
        A.restore(env, start)
        left = [left0]
        for a in seg.actions:
            _, _, _, _, info = env.step(a.reshape(1, -1))
            left.append(env.unwrapped.ee_poses()[0, 0, :3].cpu())
        assert A._hv(info) == 0, mode
        path = torch.stack(left)
        moved[mode] = (path[-1] - left0).norm(), (path[-1] - target).norm(), (path[1:] - path[:-1]).norm(dim=-1).max()
        A.restore(env, start)
    assert moved["hold"][0] < 0.01  # held
    d0 = (left0 - target).norm()
    assert moved["subgoal"][1] < 0.5 * d0, (moved["subgoal"], d0)  # well on its way to the pre-grasp
    assert moved["subgoal"][2] < CartesianControllerConfig.max_step + 0.005  # no faster than the oracle
    with pytest.raises(ValueError, match="idle_arm"):
        A.AugmentConfig(idle_arm="free")


def test_step_toward_caps_the_idle_arm_step(box_env):
    """The idle arm's per-step target: at most `speed` m from the TCP, with the goal's orientation; a
    non-finite goal is refused before any step."""
    from topovla_ms.planning.controllers import _step_toward, track_tcp_trajectory

    cur = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    goal = torch.tensor([0.3, 0.4, 0.0, 0.0, 1.0, 0.0, 0.0])
    step = _step_toward(cur, goal, 0.015)
    assert torch.allclose(step[:3], torch.tensor([0.009, 0.012, 0.0])) and torch.equal(step[3:], goal[3:])
    assert torch.equal(_step_toward(goal - torch.tensor([0.001, 0, 0, 0, 0, 0, 0]), goal, 0.015), goal)
    pose = box_env.unwrapped.ee_poses()[0, 1].cpu()[None]
    with pytest.raises(ValueError, match="other_target"):
        track_tcp_trajectory(box_env, 1, pose, other_targets=torch.full((7,), float("nan")))


def test_held_gripper_commands_follow_the_last_action():
    a = torch.zeros(1, 14)
    a[0, 6], a[0, 13] = -0.7, 0.2  # pi_base's continuous commands: closing left, opening right
    assert A.held_gripper_commands(None, a).tolist() == [-1.0, 1.0]


def test_config_validation(tmp_path):
    with pytest.raises(ValueError):
        A.AugmentConfig(task="nope")
    with pytest.raises(FileNotFoundError):
        A.AugmentConfig(policy=str(tmp_path / "missing.ckpt"))
    with pytest.raises(ValueError):
        A.AugmentConfig(active_arm=2)


def test_cable_threading_tip_pulled_back_is_threaded(tmp_path):
    cfg = _cfg(tmp_path, task="cable_threading", num_candidates=2, num_random_candidates=0)
    env = A.make_env(cfg)
    try:
        _, info = env.reset(seed=3)
        assert A._hv(info) == 0  # the tip starts in front of the ring
        assert gripper_commands(env).tolist() == [[1.0, -1.0]]  # the right fingers close on the cable
        start = A.snapshot(env)
        seg = A.correct_signature(env, cfg, start, h_star=1, gen=torch.Generator().manual_seed(0))
        assert seg is not None
        ep = A.record_segment(
            env, seg, start, cfg, source="correction", h_star=1, goal_ok=lambda inf: A._hv_ok(inf, 1), episode_info={}
        )
        assert ep is not None and ep.hv[0] == 0 and ep.hv[-1] == 1 and ep.h_star == 1
        # an oracle reset here picks up after threading (not at `align`, which would pull the tip back out)
        tracker, idx, _, _ = A._subgoal_tracker(env)
        assert tracker.subgoal_names[int(idx[0])] == "left_pre"
        outcome, cseg = A.continue_task(env, cfg, A.BasePolicy(cfg, env, torch.Generator()), A.snapshot(env), 1)
        assert outcome in ("base", "fallback") and (outcome == "base" or cseg.final_info is not None)
    finally:
        env.close()


def test_cli_set_and_positional_overrides_are_one_syntax(tmp_path):
    import argparse

    from topovla_ms.config import ConfigError

    p = argparse.ArgumentParser()
    A.add_arguments(p)
    yml = tmp_path / "a.yaml"
    yml.write_text("task: cable_threading\nepisodes: 2\nrrt: {max_iters: 50}\n")
    via_set = A.config_from_args(
        p.parse_args(
            ["--config", str(yml), "--episodes", "3", "--set", "rrt.time_limit_s=2", "--set", "num_candidates=4"]
        )
    )
    positional = A.config_from_args(
        p.parse_args(["--config", str(yml), "--episodes", "3", "rrt.time_limit_s=2", "num_candidates=4"])
    )
    assert via_set == positional
    assert (via_set.task, via_set.episodes, via_set.num_candidates, via_set.rrt) == (
        "cable_threading",
        3,
        4,
        {"max_iters": 50, "time_limit_s": 2},
    )
    with pytest.raises(ConfigError, match="num_candidatez"):
        A.config_from_args(p.parse_args(["--set", "num_candidatez=4"]))
