"""Scripted-oracle machinery: subgoal sequencing and a Cartesian TCP controller for ``pd_ee_delta_pose``.

An oracle is privileged (it reads the simulator state) and acts through the env's own action space, so
its actions are exactly what a policy could emit. Each task oracle declares an ordered list of subgoals
and, per subgoal, a target TCP pose and gripper command for both arms; :class:`ScriptedOracle` advances
every env's subgoal independently (batched) when both arms have reached their targets, or on a timeout.

Registry: ``make_oracle(env)`` looks up ``ORACLES[task_name_of(env)]``. Task oracles register with
``@register_oracle("name")``; by convention they live in ``planning/<name>_oracle.py``, imported on demand.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np
import torch
from mani_skill.utils.geometry.rotation_conversions import (
    matrix_to_euler_angles,
    matrix_to_quaternion,
    quaternion_apply,
    quaternion_invert,
    quaternion_multiply,
    quaternion_to_matrix,
)

__all__ = [
    "CartesianControllerConfig",
    "CartesianController",
    "ScriptedOracle",
    "ORACLES",
    "register_oracle",
    "make_oracle",
    "quat_angle",
]

ORACLES: dict[str, type[ScriptedOracle]] = {}


def register_oracle(task: str):
    """Class decorator: make ``make_oracle`` build this class for envs of ``task``."""

    def deco(cls):
        ORACLES[task] = cls
        cls.task = task
        return cls

    return deco


def make_oracle(env, **kwargs) -> ScriptedOracle:
    """Build the scripted oracle for ``env``'s task (wrapped envs are fine)."""
    from topovla_ms.tasks import task_name_of

    name = task_name_of(env)
    if name not in ORACLES:
        try:
            importlib.import_module(f"topovla_ms.planning.{name}_oracle")
        except ModuleNotFoundError as e:
            if e.name != f"topovla_ms.planning.{name}_oracle":
                raise
    if name not in ORACLES:
        raise KeyError(f"no oracle registered for task {name!r}; registered: {sorted(ORACLES)}")
    return ORACLES[name](**kwargs)


def quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Rotation angle (rad) between wxyz quaternions, any leading shape."""
    d = (q1 * q2).sum(-1).abs().clamp(max=1.0)
    return 2 * torch.acos(d)


@dataclass
class CartesianControllerConfig:
    """P-control of both TCPs through ``pd_ee_delta_pose`` (targets re-anchored on the current pose each step)."""

    pos_gain: float = 1.0
    """Fraction of the remaining position error commanded per control step."""
    max_step: float = 0.015
    """Largest TCP translation commanded per control step (m); 0.3 m/s at 20 Hz."""
    rot_gain: float = 1.0
    max_rot_step: float = 0.08
    """Largest rotation commanded per control step (rad)."""
    pos_scale: float = 0.1
    """Metres per unit action (the Panda ``pd_ee_delta_pose`` bound)."""
    rot_scale: float | None = None
    """Radians per unit action. ``None`` reads it from the arm controller: ManiSkill 3.0.1 multiplies the
    rotation action by ``rot_lower`` (-0.1 for the Panda), so the sign is inverted relative to ``pos``."""


class CartesianController:
    """Turn target TCP poses ``[B, 2, 7]`` (world, xyz + wxyz) into clipped flat actions ``[B, 14]``."""

    def __init__(self, config: CartesianControllerConfig | None = None):
        self.cfg = config or CartesianControllerConfig()

    def __call__(
        self, env, target: torch.Tensor, gripper: torch.Tensor, max_step: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``gripper [B, 2]`` in [-1 (closed), 1 (open)]; ``max_step [B, 2]`` optionally overrides the speed."""
        u = env.unwrapped
        cur = u.ee_poses()
        if target.shape != cur.shape:
            raise ValueError(f"target must have shape {tuple(cur.shape)}, got {tuple(target.shape)}")
        if not torch.isfinite(target).all():
            raise ValueError("target pose contains NaN or inf")
        cfg = self.cfg
        base_q = torch.stack([a.robot.pose.q for a in u.agent.agents], 1)  # [B, 2, 4]
        inv = quaternion_invert(base_q)
        dp = quaternion_apply(inv, target[..., :3] - cur[..., :3]) * cfg.pos_gain
        lim = torch.full_like(dp[..., 0], cfg.max_step) if max_step is None else max_step.to(dp)
        n = torch.linalg.norm(dp, dim=-1, keepdim=True)
        dp = dp * torch.clamp(lim[..., None] / n.clamp_min(1e-9), max=1.0)
        # root-aligned rotation: q_new = dq * q_cur in the base frame
        qt = quaternion_multiply(inv, target[..., 3:])
        qc = quaternion_multiply(inv, cur[..., 3:])
        dq = quaternion_multiply(qt, quaternion_invert(qc))
        dq = torch.where(dq[..., :1] < 0, -dq, dq)
        ang = 2 * torch.atan2(torch.linalg.norm(dq[..., 1:], dim=-1), dq[..., 0])
        scale = torch.clamp(cfg.max_rot_step / ang.clamp_min(1e-9), max=1.0) * cfg.rot_gain
        half = 0.5 * ang * scale
        axis = dq[..., 1:] / torch.linalg.norm(dq[..., 1:], dim=-1, keepdim=True).clamp_min(1e-9)
        dq_s = torch.cat([torch.cos(half)[..., None], axis * torch.sin(half)[..., None]], -1)
        euler = matrix_to_euler_angles(quaternion_to_matrix(dq_s), "XYZ")
        rot_scale = cfg.rot_scale if cfg.rot_scale is not None else _rot_scale(u)
        arm = torch.cat([dp / cfg.pos_scale, euler / rot_scale, gripper[..., None].to(dp)], -1)
        return torch.clamp(arm, -1.0, 1.0).flatten(1)


def _rot_scale(u) -> float:
    ctrl = u.agent.agents[0].controller.controllers["arm"]
    if not hasattr(ctrl.config, "rot_lower"):
        raise ValueError(f"the Cartesian controller needs a pd_ee_delta_pose arm controller, got {type(ctrl).__name__}")
    return float(np.asarray(ctrl.config.rot_lower).reshape(-1)[0])


class ScriptedOracle:
    """Base of the task oracles: batched subgoal sequencing on top of :class:`CartesianController`.

    Subclasses set ``subgoal_names`` and implement :meth:`subgoal_targets` (target poses ``[B, 2, 7]``,
    gripper ``[B, 2]`` for a given subgoal index per env) and optionally :meth:`start_subgoal` (where
    each env starts, e.g. skipping a detour) and :meth:`reached` (default: both TCPs within tolerance).

    ``noise_std`` adds Gaussian noise to every action (clipped to [-1, 1]) so a noisy oracle can stand in
    for a base policy; ``generator`` makes that noise reproducible.
    """

    subgoal_names: list[str] = []
    task: str = ""
    pos_tol: float = 0.01
    rot_tol: float = 0.1
    max_subgoal_steps: int = 80
    """A subgoal not reached within this many steps is given up on (the oracle moves on)."""

    def __init__(
        self,
        noise_std: float = 0.0,
        controller: CartesianControllerConfig | None = None,
        generator: torch.Generator | None = None,
    ):
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        self.noise_std = float(noise_std)
        self.controller = CartesianController(controller)
        self.generator = generator
        self._index: torch.Tensor | None = None
        self._steps: torch.Tensor | None = None

    # -- to implement
    def subgoal_targets(self, env, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def start_subgoal(self, env) -> torch.Tensor:
        return torch.zeros(env.unwrapped.num_envs, dtype=torch.long, device=env.unwrapped.device)

    def reached(self, env, index: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        cur = env.unwrapped.ee_poses()
        pos_ok = torch.linalg.norm(cur[..., :3] - target[..., :3], dim=-1) < self.pos_tol
        rot_ok = quat_angle(cur[..., 3:], target[..., 3:]) < self.rot_tol
        return (pos_ok & rot_ok).all(-1)

    def speed(self, env, index: torch.Tensor) -> torch.Tensor | None:
        """Per-env, per-arm max TCP step (m) for the current subgoal; ``None`` keeps the controller default."""
        return None

    # -- public API
    def reset(self, env) -> None:
        """Start a new episode (call after ``env.reset``)."""
        self._index = self.start_subgoal(env).clone()
        self._steps = torch.zeros_like(self._index)

    @property
    def subgoal_index(self) -> torch.LongTensor:
        """Current subgoal per env ``[B]``; ``len(subgoal_names)`` once done."""
        self._check()
        return self._index.clone()

    @property
    def done(self) -> torch.BoolTensor:
        self._check()
        return self._index >= len(self.subgoal_names)

    def next_subgoal_targets(self, env) -> torch.Tensor:
        """TCP poses ``[B, 2, 7]`` of the subgoal each env pursues now (the last one once done)."""
        self._check()
        idx = self._index.clamp(max=len(self.subgoal_names) - 1)
        return self.subgoal_targets(env, idx)[0]

    def act(self, env) -> torch.Tensor:
        """One privileged step: advance subgoals that are reached, then the action ``[B, 14]``."""
        self._check()
        last = len(self.subgoal_names) - 1
        idx = self._index.clamp(max=last)
        target, grip = self.subgoal_targets(env, idx)
        adv = (self.reached(env, idx, target) | (self._steps >= self.max_subgoal_steps)) & (self._index <= last)
        if adv.any():  # one advance per step per env; the new subgoal's targets drive this step
            self._index = torch.where(adv, self._index + 1, self._index)
            self._steps = torch.where(adv, torch.zeros_like(self._steps), self._steps)
            idx = self._index.clamp(max=last)
            target, grip = self.subgoal_targets(env, idx)
        action = self.controller(env, target, grip, self.speed(env, idx))
        self._steps = self._steps + 1
        if self.noise_std > 0:
            noise = torch.randn(action.shape, generator=self.generator, device=action.device) * self.noise_std
            action = torch.clamp(action + noise, -1.0, 1.0)
        return action

    def _check(self):
        if self._index is None:
            raise RuntimeError(f"{type(self).__name__}.reset(env) must be called after env.reset()")


def pose_from_rot(pos: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """``[..., 7]`` xyz + wxyz from positions ``[..., 3]`` and rotation matrices ``[..., 3, 3]``."""
    q = matrix_to_quaternion(rot)
    q = torch.where(q[..., :1] < 0, -q, q)
    return torch.cat([pos, q], -1)
