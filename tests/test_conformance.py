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
