"""The planner's IK search for the Panda TCP: many seeds per query through the project's one IK loop.

The iteration (damped least squares projected onto the joint limits every step) is
:func:`topovla_ms.ik.damped_least_squares_ik`, the same loop the tasks' reset placer runs from one seed.
What this module adds is the search: random restarts batched with an optional start configuration, a
per-iteration step cap, an optional validity test (e.g. collision-free), and a ranking that returns the
converged seed closest to the start. A query is reported solved only if the (always feasible)
configuration itself meets the tolerances.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ..ik import damped_least_squares_ik
from .kinematics import FKResult, PandaKinematics, quat_to_matrix, rotation_error


@dataclass
class IKConfig:
    """Damped least squares with per-iteration limit projection."""

    num_seeds: int = 32  # random restarts per query (the first is `q_init` when given)
    max_iters: int = 80
    damping: float = 0.05  # lambda of (J J^T + lambda^2 I)^-1; larger = steadier near singularities
    max_step: float = 0.3  # rad, per-iteration cap on |dq|_inf so the linearization stays valid
    pos_tol: float = 2e-3  # m
    rot_tol: float = 2e-2  # rad (only when a target orientation is given)
    rot_weight: float = 0.3  # m per rad: how much 1 rad of orientation error counts against 1 m
    seed_noise: float = 0.0  # rad, Gaussian jitter added to q_init for the non-uniform seeds (0 = uniform seeds)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.num_seeds < 1 or self.max_iters < 1:
            raise ValueError("num_seeds and max_iters must be >= 1")
        if self.pos_tol <= 0 or self.rot_tol <= 0 or self.damping <= 0 or self.max_step <= 0:
            raise ValueError("tolerances, damping and max_step must be positive")


@dataclass
class IKResult:
    """One answer per query; `q` is the best seed's (feasible) configuration even where `success` is False."""

    q: torch.Tensor  # [B, 7], always within the joint limits
    success: torch.Tensor  # bool [B]
    pos_error: torch.Tensor  # [B] m
    rot_error: torch.Tensor  # [B] rad (0 for position-only queries)
    num_solutions: torch.Tensor  # long [B]: how many seeds met the tolerances (and the validity check)


def solve_ik(
    kin: PandaKinematics,
    target_pos: torch.Tensor,
    target_quat: torch.Tensor | None = None,
    q_init: torch.Tensor | None = None,
    config: IKConfig | None = None,
    valid_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> IKResult:
    """Solve `B` TCP queries at once with `config.num_seeds` seeds each.

    Args:
        target_pos: `[B, 3]` TCP positions in the kinematics' frame (world if a base pose is set).
        target_quat: optional `[B, 4]` wxyz TCP orientations; `None` solves for position only.
        q_init: optional `[B, 7]` (or `[7]`) start configuration; used as the first seed and, among the
            seeds that succeed, the solution closest to it is returned (small joint motions are what an
            executed controller wants).
        valid_fn: optional `q [N, 7] -> bool [N]` extra acceptance test (e.g. collision-free).
    """
    cfg = config or IKConfig()
    dt = kin.dtype
    target_pos = torch.as_tensor(target_pos, dtype=dt)
    if target_pos.ndim == 1:
        target_pos = target_pos[None]
    if target_pos.ndim != 2 or target_pos.shape[-1] != 3:
        raise ValueError(f"target_pos must be [B, 3], got {tuple(target_pos.shape)}")
    if not torch.isfinite(target_pos).all():
        raise ValueError("target_pos contains NaN or inf")
    B, S = target_pos.shape[0], cfg.num_seeds
    R_target = None
    if target_quat is not None:
        target_quat = torch.as_tensor(target_quat, dtype=dt)
        if target_quat.ndim == 1:
            target_quat = target_quat[None].expand(B, 4)
        if target_quat.shape != (B, 4) or not torch.isfinite(target_quat).all():
            raise ValueError(f"target_quat must be finite [B, 4] wxyz, got {tuple(target_quat.shape)}")
        if (target_quat.norm(dim=-1) < 1e-6).any():
            raise ValueError("target_quat has a zero-norm quaternion")
        R_target = quat_to_matrix(target_quat).repeat_interleave(S, 0)
    if q_init is not None:
        q_init = kin._check_q(q_init)
        q_init = kin.clamp(q_init.expand(B, 7) if q_init.ndim == 1 else q_init)
        if q_init.shape != (B, 7):
            raise ValueError(f"q_init must be [B, 7] with B={B}, got {tuple(q_init.shape)}")

    gen = torch.Generator().manual_seed(cfg.seed)
    u = torch.rand(B, S, 7, generator=gen, dtype=dt)
    q = kin.lower + (kin.upper - kin.lower) * u
    if q_init is not None:
        q[:, 0] = q_init
        if cfg.seed_noise > 0:
            jitter = q_init[:, None] + cfg.seed_noise * torch.randn(B, S - 1, 7, generator=gen, dtype=dt)
            q[:, 1:] = kin.clamp(jitter)
    q = q.reshape(B * S, 7)
    p_target = target_pos.repeat_interleave(S, 0)

    def fk(q: torch.Tensor) -> tuple[torch.Tensor, FKResult]:
        f = kin.forward(q)
        return f.tcp, f

    q = damped_least_squares_ik(
        fk,
        kin.jacobian,
        q,
        kin.lower,
        kin.upper,
        p_target,
        R_target,
        rotation_error,
        iterations=cfg.max_iters,
        damping=cfg.damping,
        rot_weight=cfg.rot_weight,
        pos_tol=cfg.pos_tol,
        rot_tol=cfg.rot_tol,
        seeds_per_query=S,
        early_stop=valid_fn is None,  # with a validity test, a converged seed may still be rejected
        max_step=cfg.max_step,
    )

    T = kin.tcp_pose(q)
    pos_err = (p_target - T[:, :3, 3]).norm(dim=-1)
    rot_err = torch.zeros_like(pos_err) if R_target is None else rotation_error(R_target, T[:, :3, :3]).norm(dim=-1)
    ok = (pos_err <= cfg.pos_tol) & (rot_err <= cfg.rot_tol) & kin.within_limits(q)
    if valid_fn is not None and ok.any():
        idx = ok.nonzero().squeeze(-1)
        valid = torch.as_tensor(valid_fn(q[idx]), dtype=torch.bool).reshape(-1)
        if valid.shape[0] != idx.shape[0]:
            raise ValueError(f"valid_fn returned {valid.shape[0]} flags for {idx.shape[0]} configurations")
        ok[idx] = valid

    q, ok = q.reshape(B, S, 7), ok.reshape(B, S)
    pos_err, rot_err = pos_err.reshape(B, S), rot_err.reshape(B, S)
    # Rank: successful seeds first, then closeness to q_init (or smallest error when no q_init).
    if q_init is not None:
        secondary = (q - q_init[:, None]).norm(dim=-1)
    else:
        secondary = pos_err + cfg.rot_weight * rot_err
    score = torch.where(ok, secondary, 1e6 + pos_err + cfg.rot_weight * rot_err)
    best = score.argmin(-1)
    ar = torch.arange(B)
    return IKResult(
        q=q[ar, best],
        success=ok[ar, best],
        pos_error=pos_err[ar, best],
        rot_error=rot_err[ar, best],
        num_solutions=ok.sum(-1),
    )
