"""`topovla collect`: recording, failed-episode accounting, resume after a crash (exception and SIGKILL),
and a tiny real collection on the Box Pickup env with its oracle, replayed by ManiSkill's tool."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from topovla_ms.collect import CollectConfig, collect, config_from_args, format_summary
from topovla_ms.data.format import Dataset, read_episode
from topovla_ms.data.recorder import EpisodeRecorder
from topovla_ms.data.synthetic import FakeOracle, FakeTaskEnv

REPO = Path(__file__).resolve().parents[1]


def fake_cfg(out: Path, **kw) -> CollectConfig:
    return CollectConfig(
        task="box_pickup", out=str(out), episodes=kw.pop("episodes", 5), progress=False, image_size=(24, 32), **kw
    )


def episodes_equal(a: Path, b: Path) -> None:
    da, db = Dataset(a), Dataset(b)
    strip = lambda rs: [{k: v for k, v in vars(r).items() if k != "seconds"} for r in rs]
    assert strip(da.records) == strip(db.records)
    for ra, rb in zip(da.stored(success_only=False), db.stored(success_only=False)):
        ea, eb = da.read(ra), db.read(rb)
        for name in ("actions", "rgb", "state", "hv", "hv_value", "ee_pose", "subgoal", "success", "terminated"):
            np.testing.assert_array_equal(getattr(ea, name), getattr(eb, name), err_msg=name)
        for k in ea.env_states["articulations"]:
            np.testing.assert_array_equal(ea.env_states["articulations"][k], eb.env_states["articulations"][k])


def test_collect_records_successes_and_counts_failures(tmp_path):
    s = collect(
        fake_cfg(tmp_path / "d", episodes=6), env_factory=lambda c: FakeTaskEnv(), oracle_factory=lambda e: FakeOracle()
    )
    assert (s.attempted, s.successes, s.failures, s.skipped) == (6, 4, 2, 0)  # seeds 2 and 5 fail
    assert [r["success"] for r in s.rows] == [True, True, False, True, True, False]
    ds = Dataset(tmp_path / "d")
    assert [r.index for r in ds.stored()] == [0, 1, 3, 4]
    assert not (tmp_path / "d" / "ep_000002.h5").exists()
    ep = read_episode(tmp_path / "d" / "ep_000003.h5")
    assert ep.seed == 3 and ep.length == 12 and ep.is_success and ep.rgb.shape == (13, 24, 32, 3)
    assert ep.rgb[:, 0, 0, 0].tolist() == list(range(13))  # one render per observation, in order
    assert ep.subgoal.tolist()[:6] == [0, 0, 0, 0, 1, 1] and ep.subgoal_names == FakeOracle.subgoal_names
    assert ep.hv[0] == -1 and ep.hv[-1] == 1 and ep.h_star == 1 and ep.source == "nominal"
    assert ep.env_states["actors"]["obj"][:, 0].tolist() == list(range(13))
    assert "4 succeeded, 2 failed" in format_summary(s)
    kept = collect(
        fake_cfg(tmp_path / "k", episodes=3, keep_failed=True),
        env_factory=lambda c: FakeTaskEnv(),
        oracle_factory=lambda e: FakeOracle(),
    )
    assert kept.failures == 1 and (tmp_path / "k" / "ep_000002.h5").exists()
    assert read_episode(tmp_path / "k" / "ep_000002.h5").truncated[-1]


def test_episode_errors_count_as_failures(tmp_path):
    class Flaky(FakeOracle):
        def act(self, env):
            if env.unwrapped._seed == 1 and self._t == 3:
                raise RuntimeError("IK diverged")
            return super().act(env)

    s = collect(
        fake_cfg(tmp_path / "d", episodes=3), env_factory=lambda c: FakeTaskEnv(), oracle_factory=lambda e: Flaky()
    )
    assert [r["success"] for r in s.rows] == [True, False, False] and s.failures == 2
    rec = Dataset(tmp_path / "d").records[1]
    assert rec.file is None and "IK diverged" in rec.info["error"]
    with pytest.raises(RuntimeError, match="IK diverged"):
        collect(
            fake_cfg(tmp_path / "e", episodes=3, on_error="raise"),
            env_factory=lambda c: FakeTaskEnv(),
            oracle_factory=lambda e: Flaky(),
        )

    class Broken(FakeOracle):
        def act(self, env):
            raise RuntimeError("always broken")

    with pytest.raises(RuntimeError, match="always broken"):  # a systematic error stops the run early
        collect(
            fake_cfg(tmp_path / "f", episodes=10),
            env_factory=lambda c: FakeTaskEnv(),
            oracle_factory=lambda e: Broken(),
        )
    assert len(Dataset(tmp_path / "f").records) == 2


def test_resume_after_interrupt_matches_uninterrupted_run(tmp_path):
    collect(
        fake_cfg(tmp_path / "full", episodes=5),
        env_factory=lambda c: FakeTaskEnv(),
        oracle_factory=lambda e: FakeOracle(),
    )

    class Crashing(FakeOracle):
        calls = 0

        def act(self, env):
            Crashing.calls += 1
            if Crashing.calls == 30:  # Ctrl-C in the middle of episode 2
                raise KeyboardInterrupt
            return super().act(env)

    with pytest.raises(KeyboardInterrupt):
        collect(
            fake_cfg(tmp_path / "part", episodes=5),
            env_factory=lambda c: FakeTaskEnv(),
            oracle_factory=lambda e: Crashing(),
        )
    assert [r.index for r in Dataset(tmp_path / "part").records] == [0, 1]
    with pytest.raises(ValueError, match="--resume"):
        collect(
            fake_cfg(tmp_path / "part", episodes=5),
            env_factory=lambda c: FakeTaskEnv(),
            oracle_factory=lambda e: FakeOracle(),
        )
    with pytest.raises(ValueError, match="different config"):
        collect(
            fake_cfg(tmp_path / "part", episodes=5, seed=7, resume=True),
            env_factory=lambda c: FakeTaskEnv(),
            oracle_factory=lambda e: FakeOracle(),
        )
    s = collect(
        fake_cfg(tmp_path / "part", episodes=5, resume=True),
        env_factory=lambda c: FakeTaskEnv(),
        oracle_factory=lambda e: FakeOracle(),
    )
    assert s.skipped == 2 and s.attempted == 3
    episodes_equal(tmp_path / "full", tmp_path / "part")


_KILLED_RUN = textwrap.dedent(
    """
    import os, signal, sys
    from topovla_ms.collect import CollectConfig, collect
    from topovla_ms.data.synthetic import FakeOracle, FakeTaskEnv
    real = os.replace
    def dying_replace(src, dst):
        # SIGKILL between the .h5 and the .json rename of episode 1: the worst moment
        if str(dst).endswith("ep_000001.json"):
            os.kill(os.getpid(), signal.SIGKILL)
        real(src, dst)
    os.replace = dying_replace
    collect(CollectConfig(out=sys.argv[1], episodes=4, image_size=(24, 32), progress=False,
                          resume=len(sys.argv) > 2),
            env_factory=lambda c: FakeTaskEnv(), oracle_factory=lambda e: FakeOracle())
    """
)


def test_resume_after_sigkill_matches_uninterrupted_run(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(_KILLED_RUN)
    killed = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "part")], cwd=REPO, capture_output=True, timeout=300
    )
    assert killed.returncode == -9, killed.stderr.decode()[-2000:]
    part = tmp_path / "part"
    assert (part / "ep_000001.h5").exists() and not (part / "ep_000001.json").exists()
    ds = Dataset(part)
    assert [r.index for r in ds.records] == [0] and len(list(ds)) == 1  # finished work stays readable
    collect(
        fake_cfg(part, episodes=4, resume=True),
        env_factory=lambda c: FakeTaskEnv(),
        oracle_factory=lambda e: FakeOracle(),
    )
    collect(
        fake_cfg(tmp_path / "full", episodes=4),
        env_factory=lambda c: FakeTaskEnv(),
        oracle_factory=lambda e: FakeOracle(),
    )
    episodes_equal(tmp_path / "full", part)
    assert not list(part.glob("*.tmp"))


def test_recorder_batched_envs_end_separately():
    class TwoEnvs(FakeTaskEnv):
        def __init__(self):
            super().__init__()
            self.num_envs = 2

        def _dup(self, x):
            import torch

            return torch.cat([x, x], 0) if isinstance(x, torch.Tensor) else x

        def render_scene_rgb(self):
            return self._dup(super().render_scene_rgb())

        def robot_state(self):
            return self._dup(super().robot_state())

        def ee_poses(self):
            return self._dup(super().ee_poses())

        def scene_camera_params(self):
            return {k: self._dup(v) for k, v in super().scene_camera_params().items()}

        def get_state_dict(self):
            return {"actors": {"obj": self._dup(super().get_state_dict()["actors"]["obj"])}}

    import torch

    env = TwoEnvs()
    _, info = env.reset(seed=0)
    two = lambda i: {k: torch.cat([v, v]) for k, v in i.items()}
    rec = EpisodeRecorder(env, task="box_pickup", source="correction", max_waypoints=4, subgoal_names=["a"])
    rec.start(two(info), seeds=[10, 11])
    for t in range(6):
        rec.annotate(waypoints=[torch.rand(3, 2), torch.rand(0, 2)], prompt_kind="correction", subgoal=[t, 0])
        _, _, term, trunc, info = env.step(torch.zeros(1, 14))
        done = rec.step(torch.zeros(2, 14), two(info), torch.tensor([t == 2, False]), torch.tensor([False, t == 5]))
    assert done.all()
    a, b = rec.finish()
    assert (a.length, b.length) == (3, 6) and (a.seed, b.seed) == (10, 11)
    assert a.subgoal.tolist() == [0, 1, 2, 3] and a.waypoints_len[:3].tolist() == [3, 3, 3]
    assert b.waypoints_len.max() == 0 and a.prompt_kind[0] == 1 and a.source == "correction"
    with pytest.raises(ValueError, match="max_waypoints"):
        rec2 = EpisodeRecorder(env, task="box_pickup", max_waypoints=2)
        rec2.start(two(info))
        rec2.annotate(waypoints=[torch.rand(3, 2), torch.rand(1, 2)], prompt_kind=1)


def test_cli_flags_override_yaml(tmp_path):
    import argparse

    from topovla_ms.collect import add_arguments

    y = tmp_path / "c.yaml"
    y.write_text("task: box_pickup\nepisodes: 50\nseed: 3\nimage_size: [128, 128]\n")
    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = config_from_args(
        p.parse_args(["--config", str(y), "--episodes", "2", "--out", "x", "--set", "env_kwargs.mismatch_prob=0.5"])
    )
    assert (cfg.episodes, cfg.seed, cfg.image_size, cfg.out) == (2, 3, (128, 128), "x")
    assert cfg.env_kwargs == {"mismatch_prob": 0.5} and cfg.domain_randomization is False
    y.write_text("episode: 5\n")
    with pytest.raises(ValueError, match="unknown key"):
        config_from_args(p.parse_args(["--config", str(y)]))


@pytest.mark.sim
def test_tiny_real_box_pickup_collection_replays_bitwise_in_maniskill(tmp_path):
    """One short Box Pickup episode with the real scripted oracle, then ManiSkill's replay tool."""
    import h5py

    cfg = CollectConfig(
        task="box_pickup",
        out=str(tmp_path / "d"),
        episodes=1,
        image_size=(64, 64),
        max_steps=20,
        keep_failed=True,
        progress=False,
    )
    s = collect(cfg)  # the real env and planning.oracle.make_oracle
    assert s.attempted == 1 and s.total_episodes == 1
    path = tmp_path / "d" / "ep_000000.h5"
    ep = read_episode(path)
    assert ep.env_id == "TopoBoxPickup-v1" and ep.length == 20 and ep.actions.shape == (20, 14)
    assert ep.rgb.shape == (21, 64, 64, 3) and ep.rgb.std() > 1  # a real render per observation
    assert ep.state.shape == (21, 32) and ep.ee_pose.shape == (21, 2, 7) and ep.hv_value.shape == (21,)
    assert np.abs(ep.actions).max() <= 1.0 and ep.truncated[-1]  # cut by max_steps
    assert len(ep.subgoal_names) > 1 and ep.subgoal.max() < len(ep.subgoal_names)
    np.testing.assert_allclose(ep.state[:, 18:25], ep.ee_pose[:, 0], atol=1e-6)  # left TCP in both fields
    assert ep.control_mode == {"panda-0": "pd_ee_delta_pose", "panda-1": "pd_ee_delta_pose"}
    from topovla_ms.tasks import TopoBoxPickupEnv

    assert ep.env_kwargs["camera_width"] == 64 and ep.instruction and ep.h_star == TopoBoxPickupEnv.h_star
    # ManiSkill's replay tool (with our envs registered) re-simulates the actions from the seed in a fresh
    # process and must land on exactly the recorded env states: the trajectory is self-contained.
    r = subprocess.run(
        [sys.executable, "-m", "topovla_ms.data.replay", "--traj-path", str(path), "--allow-failure", "--save-traj"],
        cwd=tmp_path,
        capture_output=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr.decode()[-3000:]
    assert b"Replayed 1 episodes" in r.stdout + r.stderr
    (replayed,) = [p for p in (tmp_path / "d").glob("ep_000000.*.h5")]
    with h5py.File(replayed) as f:
        for group in ("actors", "articulations"):
            for name, states in ep.env_states[group].items():
                np.testing.assert_array_equal(f[f"traj_0/env_states/{group}/{name}"][()], states, err_msg=name)


def test_collect_presets_load():
    from topovla_ms.config import load_config
    from topovla_ms.tasks import TASKS

    presets = sorted((REPO / "configs" / "collect").glob("*.yaml"))
    assert {p.stem for p in presets} >= {"quickstart", *TASKS}
    for p in presets:
        cfg = load_config(CollectConfig, p)
        assert cfg.task in TASKS and cfg.episodes > 0 and cfg.out.startswith("runs/")
