"""ManiSkill3 tasks: importing this package registers TopoRopePulling-v1, TopoCableThreading-v1, TopoBoxPickup-v1.

``TASKS`` maps the short task names used across the pipeline (configs, datasets, oracles) to env ids;
``task_spec(name)`` gives a task's full :class:`TaskSpec` (declared beside its oracle in
``topovla_ms.planning.<name>_oracle``, imported on first use), and ``make_env(name, ...)`` is the one env
factory every stage uses. Adding a task: its env file, its oracle file with a ``SPEC``, one line in
``_REGISTRY``.
"""

from __future__ import annotations

import importlib
from typing import Any

from . import cable_threading, rope_pulling  # noqa: F401  (register their envs)
from .box_pickup import TopoBoxPickupEnv
from .scene import DomainRandomizationConfig, TopoBimanualEnv
from .spec import TaskSpec

# name -> (env id, module whose ``SPEC`` is the task's TaskSpec)
_REGISTRY: dict[str, tuple[str, str]] = {
    "box_pickup": ("TopoBoxPickup-v1", "topovla_ms.planning.box_pickup_oracle"),
    "cable_threading": ("TopoCableThreading-v1", "topovla_ms.planning.cable_threading_oracle"),
    "rope_pulling": ("TopoRopePulling-v1", "topovla_ms.planning.rope_pulling_oracle"),
}

TASKS: dict[str, str] = {name: env_id for name, (env_id, _) in _REGISTRY.items()}


def task_spec(name: str) -> TaskSpec:
    """The registered :class:`TaskSpec` of task ``name``."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; known: {sorted(_REGISTRY)}")
    spec = importlib.import_module(_REGISTRY[name][1]).SPEC
    if not isinstance(spec, TaskSpec) or spec.name != name or spec.env_id != TASKS[name]:
        raise TypeError(f"{_REGISTRY[name][1]}.SPEC is not the TaskSpec of {name!r} ({TASKS[name]})")
    return spec


def make_env(
    task: str,
    *,
    image_size: tuple[int, int] | None = None,
    mismatch_prob: float | None = None,
    flatten: bool = True,
    **kwargs: Any,
):
    """``gym.make`` a task's env: ``image_size`` (H, W) sets the cameras, ``mismatch_prob`` is passed where
    the task has mismatched starts (and dropped where it has none), the rest goes to ``gym.make``
    unchanged; ``flatten`` turns a Dict action space into the flat [left(7), right(7)] one."""
    import gymnasium as gym

    spec = task_spec(task)
    kw: dict[str, Any] = {}
    if image_size is not None:
        H, W = image_size
        kw.update(camera_width=int(W), camera_height=int(H))
    kw.update(spec.env_kwargs(mismatch_prob))
    kw.update(kwargs)
    env = gym.make(spec.env_id, **kw)
    if flatten and isinstance(env.action_space, gym.spaces.Dict):
        from mani_skill.utils.wrappers.flatten import FlattenActionSpaceWrapper

        env = FlattenActionSpaceWrapper(env)
    return env


def task_name_of(env) -> str:
    """Short task name (a key of ``TASKS``) of an env, wrapped or not."""
    base = getattr(env, "unwrapped", env)
    name = getattr(base, "task_name", "")
    if name not in TASKS:
        raise ValueError(f"{type(base).__name__} is not a topovla task (task_name={name!r}); known: {sorted(TASKS)}")
    return name


__all__ = [
    "TASKS",
    "TaskSpec",
    "task_spec",
    "make_env",
    "task_name_of",
    "TopoBimanualEnv",
    "TopoBoxPickupEnv",
    "DomainRandomizationConfig",
]
