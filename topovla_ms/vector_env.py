"""A batch of CPU task envs on ManiSkill's CPU vector env: gymnasium's ``AsyncVectorEnv`` over ``CPUGymWrapper``.

Each of the ``num_envs`` envs is one single-env ``physx_cpu`` task in its own (spawned) process, stepped in
parallel; :class:`CPUVectorTaskEnv` presents the batch with the slice of the batched (``physx_cuda``)
env interface that the evaluator's rollout uses, so the same batched rollout code runs on the CPU against
the real tasks:

- ``reset(seed=[...])`` / ``step(actions [B, 14])`` with ``info`` entries as torch tensors ``[B]``;
- ``unwrapped`` (itself) with ``num_envs``, ``h_star``, ``instruction``, ``task_name``, ``device``,
  ``render_scene_rgb() -> uint8 [B, H, W, 3]`` and ``robot_state() -> [B, 32]`` (called in every worker).

Methods that read the simulator directly (the scripted oracles, ``ours-gt``) need the env in-process and
do not run here. Terminations are ignored (``CPUGymWrapper(ignore_terminations=True)``): the rollout
tracks success itself and stops at its horizon, so no worker ever auto-resets mid-trial.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["CPUVectorTaskEnv", "make_cpu_vector_env"]


def _make_one(cfg: Any) -> Any:
    """Worker-side factory (module level, so spawned processes can unpickle it)."""
    import gymnasium as gym
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from topovla_ms.evaluate import make_env

    torch.set_num_threads(int(getattr(cfg, "torch_threads", 1)))
    env = CPUGymWrapper(make_env(cfg, num_envs=1), ignore_terminations=True)
    # CPUGymWrapper exposes the base env's Dict action space; the flat [left(7), right(7)] layout below it
    # (collect.make_env's FlattenActionSpaceWrapper) is what the evaluator's policies emit
    env.action_space = gym.spaces.Box(-1.0, 1.0, (14,), np.float32)
    return env


class CPUVectorTaskEnv:
    """``num_envs`` single-env CPU task envs stepped in parallel worker processes (see the module doc)."""

    def __init__(self, cfg: Any, num_envs: int, *, context: str = "spawn"):
        import gymnasium as gym

        from topovla_ms.tasks import TASKS

        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        from mani_skill.utils.registration import REGISTERED_ENVS

        env_id = TASKS[cfg.task]
        cls = REGISTERED_ENVS[env_id].cls
        self.num_envs = int(num_envs)
        self.h_star = int(cls.h_star)
        self.instruction = str(cls.instruction)
        self.task_name = str(cls.task_name)
        self.device = torch.device("cpu")
        self._max_episode_steps = (
            cfg.env_kwargs.get("max_episode_steps", cfg.max_steps) or gym.spec(env_id).max_episode_steps
        )
        self.vec = gym.vector.AsyncVectorEnv(
            [functools.partial(_make_one, cfg) for _ in range(self.num_envs)], shared_memory=False, context=context
        )
        self.action_space = self.vec.action_space  # Box [B, 14]

    spec = None

    @property
    def unwrapped(self) -> CPUVectorTaskEnv:
        return self

    def get_wrapper_attr(self, name: str) -> Any:  # what ManiSkill's find_max_episode_steps_value asks
        return getattr(self, name)

    @property
    def control_freq(self) -> int:
        return int(self.vec.get_attr("control_freq")[0])

    @staticmethod
    def _info(info: dict) -> dict[str, torch.Tensor]:
        return {
            k: torch.as_tensor(np.asarray(v))
            for k, v in info.items()
            if not k.startswith("_") and isinstance(v, np.ndarray) and v.dtype != object
        }

    def reset(self, seed: int | Sequence[int] | None = None, options: dict | None = None):
        if seed is not None and np.isscalar(seed):
            seed = [int(seed) + i for i in range(self.num_envs)]
        obs, info = self.vec.reset(seed=None if seed is None else [int(s) for s in seed], options=options)
        return obs, self._info(info)

    def step(self, action):
        a = np.asarray(torch.as_tensor(action).detach().cpu(), dtype=np.float32).reshape(self.num_envs, -1)
        obs, rew, term, trunc, info = self.vec.step(a)
        return obs, torch.as_tensor(rew), torch.as_tensor(term), torch.as_tensor(trunc), self._info(info)

    def _gather(self, name: str) -> torch.Tensor:
        return torch.cat([torch.as_tensor(x) for x in self.vec.call(name)], 0)

    def render_scene_rgb(self) -> torch.Tensor:
        return self._gather("render_scene_rgb")

    def robot_state(self) -> torch.Tensor:
        return self._gather("robot_state")

    def close(self) -> None:
        self.vec.close()


def make_cpu_vector_env(cfg: Any, num_envs: int) -> CPUVectorTaskEnv:
    return CPUVectorTaskEnv(cfg, num_envs)
