"""Batched, joint-limit-respecting inverse kinematics for the Panda TCP.

pytorch-kinematics 0.7.6 (the version mani-skill 3.0.1 pins) returns "converged" Panda solutions that
violate the joint limits, so we run our own damped-least-squares iteration and *project onto the limits
inside every iteration*: the solver only ever visits feasible configurations, and a query is reported
solved only if the clamped configuration itself meets the tolerances. Many random seeds per query run
as one batch, which is what makes the solver fast on a CPU.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from .kinematics import PandaKinematics, quat_to_matrix, rotation_error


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

    n_rows = 3 if R_target is None else 6
    lam2_eye = (cfg.damping**2) * torch.eye(n_rows, dtype=dt)
    w = torch.ones(n_rows, dtype=dt)
    if R_target is not None:
        w[3:] = cfg.rot_weight
    for it in range(cfg.max_iters):
        fk = kin.forward(q)
        T = fk.tcp
        err = p_target - T[:, :3, 3]
        J = kin.jacobian(q, fk)
        if R_target is None:
            J = J[:, :3]
            done = err.norm(dim=-1) <= cfg.pos_tol
        else:
            rerr = rotation_error(R_target, T[:, :3, :3])
            done = (err.norm(dim=-1) <= cfg.pos_tol) & (rerr.norm(dim=-1) <= cfg.rot_tol)
            err = torch.cat([err, rerr], dim=-1)
        # Stop early once every query has a converged seed (iterates are already feasible).
        if valid_fn is None and it % 4 == 3 and done.reshape(B, S).any(-1).all():
            break
        err = err * w
        Jw = J * w[:, None]
        JJt = Jw @ Jw.transpose(1, 2) + lam2_eye
        dq = (Jw.transpose(1, 2) @ torch.linalg.solve(JJt, err.unsqueeze(-1))).squeeze(-1)
        scale = (cfg.max_step / dq.abs().amax(-1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
        q = kin.clamp(q + dq * scale)  # the projection that keeps every iterate feasible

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
