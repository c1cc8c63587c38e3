"""ManiSkill conformance of the task pack (issue 17): episodes independent of what the env ran before,
visual DR re-drawn on every reset, ManiSkill's default control mode, ids visible to ManiSkill's own tools."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import topovla_ms.tasks  # noqa: F401  (registers the ids)
from topovla_ms.tasks import TASKS

pytestmark = pytest.mark.sim


def _make(env_id: str, **kw):
    return gym.make(env_id, obs_mode="state", num_envs=1, sim_backend="physx_cpu", **kw)


def _run_episode(env, seed: int, steps: int) -> torch.Tensor:
    """Flat env states ``[steps + 1, D]`` of one seeded episode under seeded uniform random actions."""
    env.reset(seed=seed)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    out = [u.get_state()[0].clone()]
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (1, 14)).astype(np.float32))
        out.append(u.get_state()[0].clone())
    return torch.stack(out)


@pytest.mark.parametrize("env_id", sorted(TASKS.values()))
def test_seeded_episodes_in_one_env_equal_fresh_envs(env_id):
    """Episodes 1..N of one env equal the same seeded episodes each in a fresh env, state for state.

    Cable Threading used to fail here from the first step of the second episode (cable joint velocities
    3.7 rad/s apart): PhysX carried solver/contact state across the reset (seed 1 then 0, 50 steps each).
    """
    seeds, steps = (1, 0), 50
    env = _make(env_id)
    try:
        in_sequence = [_run_episode(env, s, steps) for s in seeds]
    finally:
        env.close()
    for s, seq in zip(seeds, in_sequence):
        fresh_env = _make(env_id)
        try:
            fresh = _run_episode(fresh_env, s, steps)
        finally:
            fresh_env.close()
        diff = (seq - fresh).abs().max(-1).values
        bad = torch.nonzero(diff > 0).ravel()
        assert len(bad) == 0, f"seed {s}: state differs from step {int(bad[0])} (max {float(diff.max()):.3g})"


def _oracle_episode(env, seed: int, max_steps: int) -> tuple[int, torch.Tensor]:
    """(length, final flat env state) of the scripted oracle's episode from ``reset(seed=seed)``."""
    from topovla_ms.planning.oracle import make_oracle

    env.reset(seed=seed)
    oracle = make_oracle(env)
    oracle.reset(env)
    steps = 0
    while steps < max_steps:
        _, _, _, _, info = env.step(oracle.act(env))
        steps += 1
        if bool(info["success"][0]):
            break
    return steps, env.unwrapped.get_state()[0].clone()


def test_rope_oracle_episode_does_not_depend_on_the_episode_before():
    """The oracle's Rope Pulling episode from seed 2000010 is the same after seed 2000008 as in a fresh env.

    With one PhysX scene kept across resets (``reconfiguration_freq=0``) it ran 299 steps after 2000008
    and 284 after 2000015 (benchmarks/trial_history_check.py): the gripper's contacts with the rope left
    solver state behind that the env state does not hold, and evaluation reruns with ``workers > 1`` then
    differed in a few trials. 50 random steps (the test above) do not touch the rope enough to show it.
    """
    env = _make("TopoRopePulling-v1")
    try:
        _oracle_episode(env, 2000008, 320)
        after = _oracle_episode(env, 2000010, 320)
    finally:
        env.close()
    env = _make("TopoRopePulling-v1")
    try:
        fresh = _oracle_episode(env, 2000010, 320)
    finally:
        env.close()
    assert after[0] == fresh[0], f"episode lengths {after[0]} (after seed 2000008) vs {fresh[0]} (fresh env)"
    assert torch.equal(after[1], fresh[1])


def _look(env) -> np.ndarray:
    """Env 0's drawn appearance: scene-camera pose, table colour, light colours, ambient light."""
    u = env.unwrapped
    table = u._dr_groups[0].for_env(0)[0][0]
    lights = [light.color for light, _ in u._dr_lights[0]]
    amb = u.scene.sub_scenes[0].render_system.ambient_light
    return np.concatenate([u.camera_mount.pose.raw_pose[0].cpu().numpy(), table.base_color, *lights, amb])


def _physics_state(env) -> dict[str, torch.Tensor]:
    """Env states without the DR-moved camera mount."""
    sd = env.unwrapped.get_state_dict()
    out = {f"articulations/{k}": v.clone() for k, v in sd["articulations"].items()}
    out.update({f"actors/{k}": v.clone() for k, v in sd["actors"].items() if k != "scene_camera_mount"})
    return out


def test_domain_randomization_redrawn_on_unseeded_resets_and_reproducible_when_seeded():
    env = _make("TopoBoxPickup-v1", domain_randomization=True)
    try:
        env.reset(seed=3)
        a = _look(env)
        env.reset()
        b = _look(env)
        env.reset()
        c = _look(env)
        env.reset(seed=3)
        a2 = _look(env)
        state_dr = _physics_state(env)
        env.reset()
        b2 = _look(env)
    finally:
        env.close()
    assert not np.allclose(a, b) and not np.allclose(b, c) and not np.allclose(a, c)  # a new look every episode
    np.testing.assert_array_equal(a, a2)  # a seeded reset is reproducible...
    np.testing.assert_array_equal(b, b2)  # ...and so is the unseeded sequence after it
    # DR draws from its own stream: the seeded physics initial state is identical with DR off
    plain = _make("TopoBoxPickup-v1")
    try:
        plain.reset(seed=3)
        plain_state = _physics_state(plain)
        assert plain_state.keys() == state_dr.keys()
        for k in plain_state:
            torch.testing.assert_close(plain_state[k], state_dr[k], rtol=0, atol=0, msg=k)
    finally:
        plain.close()


def test_control_mode_none_is_the_documented_default():
    """ManiSkill's tools (demo_random_action, replay) pass control_mode=None for "the env's default"."""
    env = _make("TopoBoxPickup-v1", control_mode=None)
    try:
        assert env.unwrapped.control_mode == {"panda-0": "pd_ee_delta_pose", "panda-1": "pd_ee_delta_pose"}
        assert [sp.shape for sp in env.action_space.values()] == [(7,), (7,)]
    finally:
        env.close()


def test_maniskill_demo_random_action_runs_our_ids_with_a_quiet_log(tmp_path):
    """ManiSkill's own demo finds our ids through gymnasium's ``module:id`` syntax (README), runs a whole
    episode in our default control mode, and the log has none of the known noise: no URDF ``Unknown
    attribute`` lines, no per-env "sapien_cuda not found" warning."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mani_skill.examples.demo_random_action",
            "-e",
            "topovla_ms.tasks:TopoBoxPickup-v1",
            "-b",
            "physx_cpu",
            "--render-mode",
            "none",
            "-s",
            "0",
        ],
        cwd=tmp_path,
        capture_output=True,
        timeout=600,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Control mode {'panda-0': 'pd_ee_delta_pose', 'panda-1': 'pd_ee_delta_pose'}" in r.stdout
    assert "truncated tensor([True])" in r.stdout  # ran to the time limit
    assert "Unknown attribute" not in r.stderr and "sapien_cuda" not in r.stderr, r.stderr[-3000:]


def test_urdf_noise_filter_keeps_other_parser_messages(capfd):
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core

    from topovla_ms.tasks.scene import _urdf_attribute_noise_dropped

    before = core.on_error
    with _urdf_attribute_noise_dropped():
        core.on_error('Unknown attribute "D" in /robot/joint/dynamics')
        core.on_error('Unknown tag "transmission" in /robot')
    assert core.on_error is before
    err = capfd.readouterr().err
    assert "Unknown tag" in err and "Unknown attribute" not in err


def test_record_episode_video_with_info_overlay_and_trajectory(tmp_path):
    """The README's way to record our tasks: ManiSkill's RecordEpisode (through TopoRecordEpisode) with the
    info overlay and a saved trajectory, over two episodes."""
    import av
    import h5py

    from topovla_ms.video import TopoRecordEpisode

    env = gym.make(
        "TopoBoxPickup-v1",
        obs_mode="state",
        render_mode="rgb_array",
        num_envs=1,
        human_render_camera_configs=dict(width=128, height=128),
    )
    env = TopoRecordEpisode(env, str(tmp_path), save_trajectory=True, max_steps_per_video=10)
    assert env.action_space.shape == (14,)
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(3):
            env.step(env.action_space.sample())
    env.close()
    videos = sorted(tmp_path.glob("*.mp4"))
    assert [v.name for v in videos] == ["0.mp4", "1.mp4"]
    with av.open(str(videos[0])) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 4  # the reset frame and three steps
    top = frames[-1][:40].astype(int)
    green = (top[..., 1] > 180) & (top[..., 0] < 120) & (top[..., 2] < 120)
    assert green.sum() > 50  # the overlay's green text (reward, success, hv, ...)
    (traj,) = tmp_path.glob("*.h5")
    with h5py.File(traj) as f:
        assert f["traj_0/actions"].shape == (3, 14) and f["traj_1/actions"].shape == (3, 14)


@pytest.mark.slow
def test_collected_multi_episode_cable_dataset_replays_exactly(tmp_path):
    """Two Cable Threading episodes collected in one env; the second, replayed by ManiSkill's tool in a fresh
    process, lands on the recorded env states exactly. Before the fresh-scene-per-episode fix it diverged
    at step 101 (cable joints up to 26 rad/s apart), hence the episode length."""
    import h5py

    from topovla_ms.collect import CollectConfig, collect
    from topovla_ms.data.format import read_episode

    cfg = CollectConfig(
        task="cable_threading",
        out=str(tmp_path / "d"),
        episodes=2,
        image_size=(16, 16),
        max_steps=105,
        keep_failed=True,
        progress=False,
    )
    assert collect(cfg).total_episodes == 2
    path = tmp_path / "d" / "ep_000001.h5"
    ep = read_episode(path)
    assert ep.length == 105
    r = subprocess.run(
        [sys.executable, "-m", "topovla_ms.data.replay", "--traj-path", str(path), "--allow-failure", "--save-traj"],
        cwd=tmp_path,
        capture_output=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr.decode()[-3000:]
    (replayed,) = (tmp_path / "d").glob("ep_000001.*.h5")
    with h5py.File(replayed) as f:
        for group in ("actors", "articulations"):
            for name, states in ep.env_states[group].items():
                np.testing.assert_array_equal(f[f"traj_0/env_states/{group}/{name}"][()], states, err_msg=name)
