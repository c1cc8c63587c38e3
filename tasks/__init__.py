"""ManiSkill3 tasks: importing this package registers TopoRopePulling-v1, TopoCableThreading-v1, TopoBoxPickup-v1.

``TASKS`` maps the short task names used across the pipeline (configs, datasets, oracles) to env ids.
"""

from __future__ import annotations

from .scene import DomainRandomizationConfig, TopoBimanualEnv
from .box_pickup import TopoBoxPickupEnv
from . import cable_threading, rope_pulling  # noqa: F401  (register their envs)

TASKS: dict[str, str] = {
    "box_pickup": "TopoBoxPickup-v1",
    "cable_threading": "TopoCableThreading-v1",
    "rope_pulling": "TopoRopePulling-v1",
}

def task_name_of(env) -> str:
    """Short task name (a key of ``TASKS``) of an env, wrapped or not."""
    base = getattr(env, "unwrapped", env)
    name = getattr(base, "task_name", "")
    if name not in TASKS:
        raise ValueError(f"{type(base).__name__} is not a topovla task (task_name={name!r}); known: {sorted(TASKS)}")
    return name


__all__ = ["TASKS", "task_name_of", "TopoBimanualEnv", "TopoBoxPickupEnv", "DomainRandomizationConfig"]
