"""TopoRopePulling-v1 and TopoCableThreading-v1: construction, determinism, h^v on built states, success, DR."""

import numpy as np
import pytest
import torch

from topovla_ms.tasks.cable_threading import lift_closure
from topovla_ms.tasks.ring import RingConfig, ring_centreline
from topovla_ms.topology import hv_signature


def _ring_pose(centre, yaw=0.0):
    return torch.tensor([[*centre, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]], dtype=torch.float32)


# ---------------------------------------------------------------- the loop design, without the simulator
@pytest.mark.parametrize("yaw", [0.0, 0.15, -0.3])
def test_lift_closure_counts_only_cable_passes(yaw):
    """Threaded -> 1; beside / under / over the ring -> 0; threaded and pulled back -> 0."""
    cfg = RingConfig()
    pose = _ring_pose([0.45, 0.0, 0.2], yaw)
    ring = ring_centreline(pose, cfg)
    axis = torch.tensor([-np.sin(yaw), np.cos(yaw), 0.0], dtype=torch.float32)
    side = torch.tensor([np.cos(yaw), np.sin(yaw), 0.0], dtype=torch.float32)
    c = pose[0, :3]
    anchor = c - 0.6 * axis
    anchor[2] = 0.01
    s = torch.linspace(0, 1, 30)[:, None]

    def path(*pts):
        pts = torch.stack(pts)
        seg = [pts[i] + s * (pts[i + 1] - pts[i]) for i in range(len(pts) - 1)]
        return torch.cat(seg)[None]

    def hv(cable):
        res = hv_signature(lift_closure(cable, 1.5), ring)
        assert bool(res.valid), f"loops touch: min distance {float(res.min_distance):.4f}"
        return int(res.hv)

    before = c - 0.05 * axis
    through = c + 0.15 * axis
    assert hv(path(anchor, before)) == 0
    assert hv(path(anchor, before, through)) == 1
    beside = c + 0.2 * side
    assert hv(path(anchor, beside, beside + 0.2 * axis)) == 0
    under = c - torch.tensor([0.0, 0.0, 0.15])  # below the ring, past the post
    assert hv(path(anchor, under + 0.05 * side, under + 0.05 * side + 0.2 * axis)) == 0
    over = c + torch.tensor([0.0, 0.0, 0.2])
    assert hv(path(anchor, over, over + 0.2 * axis)) == 0
    # pulled back out through the ring: unthreaded again
    assert hv(path(anchor, before, through, c - 0.1 * axis)) == 0
    # threaded, then the tip brought back around the outside: still linked (only pulling back unthreads)
    assert hv(path(anchor, before, through, c + 0.2 * axis + 0.2 * side, c - 0.2 * axis + 0.2 * side)) == 1


# ---------------------------------------------------------------- in the simulator
@pytest.fixture(scope="module")
def cable_env():
    import gymnasium as gym
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper

    import topovla_ms.tasks  # noqa: F401  (registers the ids)

    env = FlattenActionSpaceWrapper(gym.make("TopoCableThreading-v1", obs_mode="state", sim_backend="physx_cpu"))
    yield env
    env.close()


@pytest.fixture(scope="module")
def rope_env():
    import gymnasium as gym
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper

    import topovla_ms.tasks  # noqa: F401

    env = FlattenActionSpaceWrapper(gym.make("TopoRopePulling-v1", obs_mode="state", sim_backend="physx_cpu"))
    yield env
    env.close()


def _state(u, rope):
    return torch.cat([rope.centreline().flatten(), u.robot_state().flatten()])


@pytest.mark.sim
@pytest.mark.parametrize("which", ["cable", "rope"])
def test_reset_is_deterministic_and_contract(which, cable_env, rope_env):
    env = cable_env if which == "cable" else rope_env
    u = env.unwrapped
    rope = u.cable if which == "cable" else u.rope
    _, info = env.reset(seed=11)
    s1 = _state(u, rope)
    env.reset(seed=12)
    s_other = _state(u, rope)
    _, info = env.reset(seed=11)
    torch.testing.assert_close(_state(u, rope), s1)
    assert not torch.allclose(s_other, s1)
    assert env.action_space.shape == (14,)
    for k in ("hv", "hv_value", "hv_valid", "hv_correct", "success"):
        assert k in info, k
    assert int(info["hv"]) == 0 and bool(info["hv_valid"])
    assert not bool(info["success"])
    assert isinstance(u.instruction, str) and u.instruction
    assert u.h_star == (1 if which == "cable" else 0)
    assert bool(info["hv_correct"]) == (which == "rope")


@pytest.mark.sim
@pytest.mark.parametrize("which", ["cable", "rope"])
def test_random_actions_keep_state_finite(which, cable_env, rope_env):
    env = cable_env if which == "cable" else rope_env
    u = env.unwrapped
    rope = u.cable if which == "cable" else u.rope
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(15):
        _, r, _, _, info = env.step(rng.uniform(-1, 1, 14).astype(np.float32))
        assert torch.isfinite(torch.as_tensor(r)).all()
    assert rope.is_finite().all()
    assert torch.isfinite(u.robot_state()).all()
    assert bool(info["hv_valid"]) or float(info["hv_min_distance"]) < 0.01


@pytest.mark.sim
def test_rope_tip_starts_beyond_reach_and_success_on_built_state(rope_env):
    from mani_skill.utils.structs.pose import Pose

    u = rope_env.unwrapped
    for seed in (0, 1, 2):
        rope_env.reset(seed=seed)
        tip = u.rope.tip()[0]
        bases = torch.stack([a.robot.pose.p[0] for a in u.agent.agents])
        assert torch.linalg.norm(tip[:2] - bases[:, :2], dim=-1).min() > 0.85
    # build a straight rope whose tip lies on the goal centre
    c = u.rope_config
    goal = u.goal_pos[0]
    yaw = np.pi / 2  # rope runs along +y, ending at the goal
    root = torch.tensor(
        [[goal[0], goal[1] - c.length + 0.5 * c.link_length, c.radius + 0.002, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]],
        dtype=torch.float32,
    )
    u.rope.set_configuration(Pose.create(root), torch.zeros(1, c.num_joints))
    info = u.evaluate()
    assert bool(info["success"]) and int(info["hv"]) == 0 and float(info["tip_to_goal"]) < 0.01
    root[0, 1] -= 0.2  # tip 0.2 m short of the goal
    u.rope.set_configuration(Pose.create(root), torch.zeros(1, c.num_joints))
    assert not bool(u.evaluate()["success"])


@pytest.mark.sim
def test_cable_threaded_state_gives_hv_1_and_success(cable_env):
    from mani_skill.utils.structs.pose import Pose

    from topovla_ms.tasks.rope_pulling import set_arm_top_down, top_down_rot

    u = cable_env.unwrapped
    cable_env.reset(seed=4)
    c = u.cable_config
    axis = u.ring_axis()[0]
    yaw = float(torch.atan2(axis[1], axis[0]))
    goal = u.goal_pos[0]

    def place_straight(offset):
        # a straight cable along the axis whose tip ends at the goal (+ offset), anchor far behind the ring
        start = goal + offset - axis * c.length
        root = torch.cat([start + axis * 0.5 * c.link_length, torch.tensor([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])])[
            None
        ].float()
        u.cable.set_configuration(Pose.create(root), torch.zeros(1, c.num_joints))

    place_straight(torch.zeros(3))
    info = u.evaluate()
    assert int(info["hv"]) == 1 and bool(info["hv_valid"]) and bool(info["threaded"])
    assert bool(info["tip_in_goal"])
    assert not bool(info["success"]), "nobody holds the tip: not a success"
    # the left gripper closes on the tip link
    tip_link = u.cable.link_positions()[:, -1]
    set_arm_top_down(
        u, 0, torch.tensor([0]), tip_link, top_down_rot(axis[None], tip_link - u.left_agent.robot.pose.p), exact=True
    )
    q = u.left_agent.robot.get_qpos().clone()
    q[:, 7:] = c.radius - 0.002
    u.left_agent.reset(q)
    info = u.evaluate()
    assert bool(info["tip_held"][0, 0]) and bool(info["success"])
    # the same tip pose reached *beside* the ring (not threaded): h^v = 0, no success
    side = torch.cross(torch.tensor([0.0, 0.0, 1.0]), axis, dim=0)
    start = goal - axis * 0.3
    # route: a straight cable passing 0.2 m beside the ring centre, ending at the goal: bend it at the end
    root = torch.cat(
        [
            start + side * 0.2 - axis * (c.length - 0.3) + axis * 0.5 * c.link_length,
            torch.tensor([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]),
        ]
    )[None].float()
    u.cable.set_configuration(Pose.create(root), torch.zeros(1, c.num_joints))
    info = u.evaluate()
    assert int(info["hv"]) == 0 and not bool(info["success"])


@pytest.mark.sim
@pytest.mark.parametrize("seed", [0, 1])
def test_cable_start_grasp_holds_through_lift_and_drag(cable_env, seed):
    """The right gripper starts closed on the cable; moving it keeps the cable held and finite (200 Hz)."""
    u = cable_env.unwrapped
    cable_env.reset(seed=seed)
    k = u.grasp_link
    assert torch.linalg.norm(u.cable.link_positions()[0, k] - u.ee_poses()[0, 1, :3]) < 0.005
    for move in ([0, 0, 0.5], [0, -0.5, 0], [0.4, 0, -0.3]):
        a = np.zeros(14, dtype=np.float32)
        a[7:10] = move
        a[13] = -1.0
        a[6] = 1.0
        for _ in range(6):
            cable_env.step(a)
        assert u.cable.is_finite().all()
        gap = torch.linalg.norm(u.cable.link_positions()[0] - u.ee_poses()[0, 1, :3], dim=-1).min()
        assert gap < 0.02, f"cable dropped after move {move}: {gap:.3f} m"


@pytest.mark.sim
@pytest.mark.parametrize("env_id", ["TopoCableThreading-v1", "TopoRopePulling-v1"])
def test_domain_randomization_changes_pixels_not_physics(env_id):
    import gymnasium as gym

    import topovla_ms.tasks  # noqa: F401

    states, images = [], []
    for dr in (False, True):
        env = gym.make(env_id, obs_mode="state", domain_randomization=dr, camera_width=96, camera_height=96)
        env.reset(seed=7)
        u = env.unwrapped
        rope = u.cable if hasattr(u, "cable") else u.rope
        states.append(torch.cat([rope.centreline().flatten(), u.robot_state().flatten(), u.goal_pos.flatten()]))
        images.append(u.render_scene_rgb()[0].float())
        env.close()
    torch.testing.assert_close(states[0], states[1])
    assert (images[0] - images[1]).abs().mean() > 5.0


@pytest.mark.sim
@pytest.mark.parametrize("which", ["cable", "rope"])
def test_oracle_succeeds_and_exposes_subgoals(which, cable_env, rope_env):
    """One nominal seed per task (the 50-seed rate is in BENCHMARKS.md): success, h^v never wrong at the end."""
    from topovla_ms.planning.oracle import make_oracle

    env = cable_env if which == "cable" else rope_env
    oracle = make_oracle(env)
    env.reset(seed=100)
    oracle.reset(env)
    seen, hvs = set(), []
    import gymnasium as gym

    env_id = "TopoCableThreading-v1" if which == "cable" else "TopoRopePulling-v1"
    for _ in range(gym.spec(env_id).max_episode_steps):
        action = oracle.act(env)
        assert action.shape == (1, 14) and torch.isfinite(action).all() and action.abs().max() <= 1
        seen.add(int(oracle.subgoal_index[0]))
        targets = oracle.next_subgoal_targets(env)
        assert targets.shape == (1, 2, 7)
        _, _, _, trunc, info = env.step(action)
        hvs.append(int(info["hv"]))
        if bool(oracle.done.all()) or bool(trunc.any()):
            break
    assert bool(info["success"]), f"{which} oracle failed on seed 100"
    assert bool(oracle.done.all())
    names = oracle.subgoal_names
    if which == "cable":
        assert seen >= set(range(len(names)))  # every subgoal visited, in order
        assert hvs[0] == 0 and hvs[-1] == 1  # the threading transition
    else:
        assert set(hvs) == {0}
        assert {names.index("pull_1"), names.index("pull_2")} <= seen  # at least two pulls, alternating arms


@pytest.mark.sim
@pytest.mark.parametrize("which", ["cable", "rope"])
def test_restored_env_state_restores_task_geometry(which, cable_env, rope_env):
    """Goal, ring and rope come back with ``set_state_dict`` (replays, Algorithm 1's restores)."""
    env = cable_env if which == "cable" else rope_env
    u = env.unwrapped
    env.reset(seed=21)
    for _ in range(3):
        env.step(np.zeros(14, dtype=np.float32))
    state = u.get_state_dict()
    before = u.evaluate()
    goal = u.goal_pos.clone()
    env.reset(seed=22)
    assert not torch.allclose(u.goal_pos, goal)
    u.set_state_dict(state)
    torch.testing.assert_close(u.goal_pos, goal)
    after = u.evaluate()
    for key in ("hv", "tip_to_goal", "success"):
        torch.testing.assert_close(after[key], before[key], atol=1e-5, rtol=0)
