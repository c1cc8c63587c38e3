"""TopoBoxPickup-v1: h^v on constructed states, success detection, mismatched starts, the scripted oracle."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

import topovla_ms.tasks  # noqa: F401  (registers the envs)
from topovla_ms.planning.box_pickup_oracle import BoxPickupOracle
from topovla_ms.planning.oracle import ORACLES, CartesianController, make_oracle

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env():
    e = gym.make("TopoBoxPickup-v1", obs_mode="state", sim_backend="physx_cpu", num_envs=1)
    yield e
    e.close()


def _info(env):
    return env.unwrapped.get_info()


def _place_in_handles(env, closed: bool = True):
    """Constructed state: both TCPs at their grasp points (IK), gripper closed or open."""
    u = env.unwrapped
    idx = torch.arange(1)
    rot = u.handle_target_rotation()
    grasp = u.grasp_points()
    for a in range(2):
        err = u._set_arm_tcp(a, idx, grasp[:, a], rot[:, a], qpos_noise=0.0)
        assert err.item() < 5e-3
        q = u.agent.agents[a].robot.get_qpos().clone()
        q[:, 7:] = 0.0 if closed else 0.04
        u.agent.agents[a].robot.set_qpos(q)


def _lift_box(env, dz: float):
    u = env.unwrapped
    raw = u.box.pose.raw_pose.clone()
    raw[:, 2] += dz
    u.box.set_pose(raw)


def test_nominal_start_has_correct_signature(env):
    for seed in (0, 1, 2):
        _, info = env.reset(seed=seed)
        assert not info["mismatched"].item()
        assert info["hv"].item() == 0 and info["hv_valid"].item() and info["hv_correct"].item()
        assert info["ever_hv_correct"].item()
        assert not info["success"].item()
        # both TCPs start in front of the gate, outside the posts
        u = env.unwrapped
        tcp = u.ee_poses()[0, :, :3]
        assert (tcp[:, 0] < u.gate_x[0]).all() and (tcp[:, 1].abs() > u.rack_half_width[0]).all()


def test_mismatched_start_has_signature_one(env):
    for seed in (0, 3):
        _, info = env.reset(seed=seed, options=dict(mismatch=True))
        u = env.unwrapped
        tcp = u.ee_poses()[0, 1, :3]
        assert tcp[0] > u.gate_x[0] and tcp[1].abs() < u.rack_half_width[0] and tcp[2] < u.rack_height[0]
        assert info["mismatched"].item()
        assert info["hv"].item() == 1 and info["hv_valid"].item()
        assert abs(info["hv_value"].item() - 1.0) < 1e-3
        assert not info["hv_correct"].item() and not info["ever_hv_correct"].item()


def test_mismatch_probability_via_kwarg_and_options():
    e = gym.make("TopoBoxPickup-v1", sim_backend="physx_cpu", mismatch_prob=1.0)
    try:
        _, info = e.reset(seed=0)
        assert info["mismatched"].item() and info["hv"].item() == 1
        _, info = e.reset(seed=0, options=dict(mismatch_prob=0.0))
        assert not info["mismatched"].item() and info["hv"].item() == 0
    finally:
        e.close()
    with pytest.raises(ValueError, match="mismatch_prob"):
        gym.make("TopoBoxPickup-v1", sim_backend="physx_cpu", mismatch_prob=1.5)


def test_constructed_states_hv(env):
    env.reset(seed=4)
    u = env.unwrapped
    idx = torch.arange(1)
    # right arm moved through the gate opening -> 1
    tgt = torch.tensor([[u.gate_x[0] + 0.07, -0.02, 0.16]])
    u._set_arm_tcp(1, idx, tgt, u.handle_target_rotation()[:, 1], qpos_noise=0.0)
    info = _info(env)
    assert info["hv"].item() == 1 and info["hv_valid"].item()
    # the left arm through the gate as well: the two crossings cancel -> 0 (wrong, but that's the topology)
    u._set_arm_tcp(
        0, idx, torch.tensor([[u.gate_x[0] + 0.07, 0.03, 0.16]]), u.handle_target_rotation()[:, 0], qpos_noise=0.0
    )
    assert _info(env)["hv"].item() == 0
    # both arms outside the posts, in the handles -> 0
    _place_in_handles(env)
    info = _info(env)
    assert info["hv"].item() == 0 and info["hv_valid"].item()


def test_success_on_constructed_states(env):
    env.reset(seed=5)
    u = env.unwrapped
    _place_in_handles(env, closed=True)
    info = _info(env)
    assert info["in_handle"].all() and info["grasp_held"].all()
    assert not info["success"].item()  # not lifted yet
    _lift_box(env, u.lift_height + 0.01)
    assert not _info(env)["success"].item()  # the box moved away from the fingers
    _place_in_handles(env, closed=True)
    info = _info(env)
    assert info["is_lifted"].item() and info["grasp_held"].all() and info["success"].item()
    # open gripper: the grasp is not held
    _place_in_handles(env, closed=False)
    assert not _info(env)["success"].item()
    # lifted box but the right TCP outside its handle
    _place_in_handles(env, closed=True)
    u._set_arm_tcp(
        1,
        torch.arange(1),
        u.grasp_points()[:, 1] - torch.tensor([[0.15, 0.0, 0.0]]),
        u.handle_target_rotation()[:, 1],
        qpos_noise=0.0,
    )
    info = _info(env)
    assert not info["in_handle"][0, 1].item() and not info["success"].item()


def test_dense_reward_is_bounded(env):
    env.reset(seed=6)
    _, rew, _, _, info = env.step(torch.zeros(1, 14))
    assert 0.0 <= rew.item() <= 1.0  # normalized_dense by default


def test_oracle_registry_and_api(env):
    assert ORACLES["box_pickup"] is BoxPickupOracle
    oracle = make_oracle(env)
    assert isinstance(oracle, BoxPickupOracle)
    with pytest.raises(RuntimeError, match="reset"):
        oracle.act(env)
    env.reset(seed=7)
    oracle.reset(env)
    assert oracle.subgoal_names[oracle.subgoal_index.item()] == "pre_grasp"  # nominal: no detour
    tg = oracle.next_subgoal_targets(env)
    assert tg.shape == (1, 2, 7)
    a = oracle.act(env)
    assert a.shape == (1, 14) and (a.abs() <= 1).all()
    with pytest.raises(ValueError, match="noise_std"):
        BoxPickupOracle(noise_std=-1.0)
    noisy = make_oracle(env, noise_std=0.3, generator=torch.Generator().manual_seed(0))
    noisy.reset(env)
    assert not torch.allclose(noisy.act(env), oracle.act(env))
    with pytest.raises(ValueError, match="shape"):
        CartesianController()(env, torch.zeros(1, 7), torch.zeros(1, 2))


def _run_oracle(env, seed: int, mismatch: bool):
    env.reset(seed=seed, options=dict(mismatch=mismatch))
    oracle = make_oracle(env)
    oracle.reset(env)
    visited = [oracle.subgoal_index.item()]
    info = None
    for _ in range(REGISTERED_ENVS["TopoBoxPickup-v1"].max_episode_steps):
        _, _, _, _, info = env.step(oracle.act(env))
        visited.append(oracle.subgoal_index.item())
        if info["success"].item():
            break
    return info, visited, oracle


@pytest.mark.parametrize("seed", [0, 1])
def test_oracle_succeeds_nominal(env, seed):
    info, visited, oracle = _run_oracle(env, seed, mismatch=False)
    assert info["success"].item()
    assert visited == sorted(visited)  # subgoals only advance
    assert visited[0] == oracle.subgoal_names.index("pre_grasp")
    assert oracle.subgoal_names[visited[-1]] == "lift"


def test_oracle_handles_mismatched_start(env):
    info, visited, oracle = _run_oracle(env, 2, mismatch=True)
    assert visited[0] == 0  # starts with the detour: retract, around the post
    assert "around_post" in [oracle.subgoal_names[i] for i in visited]
    assert info["success"].item() and info["ever_hv_correct"].item()


def test_restored_state_rederives_the_rack(env):
    env.reset(seed=8, options=dict(mismatch=True))
    u = env.unwrapped
    state = u.get_state_dict()
    expect = (u.gate_x.clone(), u.rack_half_width.clone(), u.rack_height.clone(), _info(env)["hv"].clone())
    for seed in range(9, 20):  # find an episode with another rack
        env.reset(seed=seed)
        if not torch.equal(u.rack_half_width, expect[1]) or not torch.equal(u.rack_height, expect[2]):
            break
    _, info = env.reset(options=dict(reset_to_env_states=dict(env_states=state)))
    torch.testing.assert_close(u.gate_x, expect[0])
    torch.testing.assert_close(u.rack_half_width, expect[1])
    torch.testing.assert_close(u.rack_height, expect[2])
    assert info["hv"].item() == expect[3].item() == 1
    assert not info["ever_hv_correct"].item()


def test_bad_mismatch_options_raise(env):
    with pytest.raises(ValueError, match="mismatch_prob"):
        env.reset(seed=0, options=dict(mismatch_prob=-0.1))
    with pytest.raises(ValueError, match="one per reset env"):
        env.reset(seed=0, options=dict(mismatch=[True, False, True]))
