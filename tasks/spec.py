"""`TaskSpec`: everything the stages need to know about one task, in one frozen record.

The env (`tasks/<task>.py`) is what the policy sees; the spec is declared beside the task's oracle
(`planning/<task>_oracle.py`, the privileged side) and registered by one line in `tasks/__init__.py`.
Stage modules (collect, augment, evaluate, vlm_eval) read the spec and never branch on a task's name; the
gallery reads recorded datasets and names no task at all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["TaskSpec", "no_correction_candidates", "free_orientation"]


def no_correction_candidates(env: Any, arm: int, n: int, gen: torch.Generator) -> torch.Tensor:
    """A task without task-informed correction targets: only the random ones around the TCP are tried."""
    return torch.zeros(0, 3)


def free_orientation(env: Any, arm: int) -> torch.Tensor | None:
    """Candidates leave the TCP orientation free (the planner's IK picks it)."""
    return None


@dataclass(frozen=True)
class TaskSpec:
    """One task of the pack, as the pipeline's stages see it."""

    name: str  # short name used in configs, datasets and reports (the env class's ``task_name``)
    env_id: str  # the registered ManiSkill env id
    oracle: Callable[..., Any]  # () -> ScriptedOracle for this task's env
    # Algorithm 1's planning hooks, all on a single env (index 0) and the planning arm ``arm``:
    planning_world: Callable[[Any, int], tuple[Any, Any]]  # (env, arm) -> (CollisionWorld, PandaKinematics)
    # (env, arm, n, gen) -> [<= n, 3] task-informed CorrectSignature targets (where the h* region lies)
    correction_candidates: Callable[[Any, int, int, torch.Generator], torch.Tensor] = no_correction_candidates
    # (env, arm) -> [4] wxyz target orientation of the candidates, or None (free)
    correction_orientation: Callable[[Any, int], torch.Tensor | None] = free_orientation
    active_arm: int = 1  # the arm Algorithm 1 perturbs, corrects and prompts
    perturb_std: float = 0.05  # m, PerturbState's scale
    touch_ok: tuple[str, ...] = ()  # scene actors the active arm may touch (the cable it holds)
    mismatched_starts: bool = False  # whether the env takes ``mismatch_prob`` / ``options["mismatch"]``

    def __post_init__(self) -> None:
        if self.active_arm not in (0, 1):
            raise ValueError(f"{self.name}: active_arm must be 0 or 1, got {self.active_arm}")
        if not self.perturb_std > 0:
            raise ValueError(f"{self.name}: perturb_std must be > 0, got {self.perturb_std}")
        if not isinstance(self.touch_ok, tuple):
            raise TypeError(f"{self.name}: touch_ok must be a tuple of actor names")

    def env_kwargs(self, mismatch_prob: float | None = None) -> dict[str, Any]:
        """The task-specific ``gym.make`` kwargs: ``mismatch_prob`` where the task has mismatched starts."""
        return {"mismatch_prob": float(mismatch_prob)} if self.mismatched_starts and mismatch_prob is not None else {}
