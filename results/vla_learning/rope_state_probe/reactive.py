"""A Rope Pulling expert whose action is a function of the current state alone (issue 13, DAgger's expert).

The scripted oracle (`planning/rope_pulling_oracle.py`) is a good demonstrator and a poor DAgger expert:
its action depends on its own subgoal counter, so at a state the policy reaches off the oracle's own path
its label can disagree with what the demonstrations did there (`README.md`, "DAgger"). This expert decides
every step from what the probe sees -- both arms' joints and TCP poses, the rope links, the goal -- with
the oracle's geometry (reach, grasp heights, pull targets, speeds):

- an arm *holds* the rope when its fingers are closed on a link (gap 1-3.5 cm, a link centre within
  1.5 cm of the TCP); a holding arm lifts to the carry height, pulls (to the goal when it holds the tip
  link, else straight back to ``pull_to``) and opens at the target;
- otherwise the *active* arm is the one reaching the link nearest the tip (ties: the arm already nearer
  that link); it hovers above the link, descends with the fingers open, and closes once at grasp height;
  fingers closed on nothing (gap < 1 cm) open again while rising;
- the other arm rises clear of the table and waits at its home pose; the active arm waits while the
  other is still over its grasp point.

    python results/vla_learning/rope_state_probe/reactive.py --episodes 30 [--seed 100000]  # drive it alone
    python results/vla_learning/rope_state_probe/reactive.py --collect-to DIR --episodes 40 [--seed 0]
        # image demonstrations as `topovla collect --config configs/collect/rope_pulling.yaml` records them
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

from topovla_ms.planning.oracle import CartesianController, pose_from_rot
from topovla_ms.planning.rope_pulling_oracle import RopePullingOracle as O
from topovla_ms.tasks.rope_pulling import top_down_rot

HOLD_WIDTH = (0.01, 0.035)
"""Finger gap (m) of a gripper closed on the rope (~0.022); below it the gripper closed on nothing."""
HOLD_DIST = 0.015


class ReactiveRopeExpert:
    """``act(env) -> [B, 14]`` from the current state; ``reset`` only clears counters (no hidden phase)."""

    hover_z, carry_z, retreat_z = O.hover_z, O.carry_z, O.retreat_z
    reach_radius, min_x, home, clearance = O.reach_radius, O.min_x, O.home, O.clearance
    fast, pull_speed, slow = O.fast, O.pull_speed, O.slow
    xy_tol = 0.008
    """Horizontal TCP-to-link error under which the arm descends (and closes at grasp height)."""
    grasp_band = 0.006
    """Height above the link centre under which the open fingers close."""
    release_tol = 0.015
    pull_to = (0.22, 0.06)
    """Intermediate pulls end at x = pull_to[0], y = +-pull_to[1] on the pulling arm's side."""
    goal_margin = O.goal_margin

    subgoal_names = ["approach", "hold"]
    """Not subgoals to sequence: the phase each step's state put the active arm in (the recorder's label)."""

    def __init__(self, xy_tol: float | None = None, grasp_band: float | None = None):
        """`xy_tol` / `grasp_band` override the class defaults (a looser, learner-aware expert)."""
        if xy_tol is not None:
            self.xy_tol = float(xy_tol)
        if grasp_band is not None:
            self.grasp_band = float(grasp_band)
        if not (self.xy_tol > 0 and self.grasp_band > 0):
            raise ValueError(f"xy_tol and grasp_band must be > 0, got {self.xy_tol} and {self.grasp_band}")
        self.controller = CartesianController()
        self.misses = 0
        self.early = 0
        self._phase: torch.Tensor | None = None

    def reset(self, env) -> None:
        self.misses = 0
        self._phase = torch.zeros(env.unwrapped.num_envs, dtype=torch.long, device=env.unwrapped.device)

    @property
    def subgoal_index(self) -> torch.Tensor:
        return self._phase.clone()

    @property
    def done(self) -> torch.Tensor:
        return torch.zeros_like(self._phase, dtype=torch.bool)  # the env's success ends an episode

    def _reach_best(self, u, pos: torch.Tensor) -> torch.Tensor:
        """``[B, 2]``: per arm the index of the link nearest the tip it reaches top-down (-1 if none)."""
        base = torch.stack([a.robot.pose.p for a in u.agent.agents], 1)  # [B, 2, 3]
        horiz = torch.linalg.norm(pos[:, None, :, :2] - base[:, :, None, :2], dim=-1)  # [B, 2, L]
        ok = (horiz < self.reach_radius) & (pos[:, None, :, 0] > self.min_x)
        idx = torch.arange(pos.shape[1], device=pos.device).expand_as(ok)
        return torch.where(ok, idx, torch.full_like(idx, -1)).max(-1).values

    def act(self, env) -> torch.Tensor:
        u = env.unwrapped
        b, dev = u.num_envs, u.device
        ar = torch.arange(b, device=dev)
        poses = u.rope.link_poses()
        pos = poses[..., :3]
        n = pos.shape[1]
        q = u.robot_state()
        width = torch.stack([q[:, 7] + q[:, 8], q[:, 16] + q[:, 17]], 1)  # [B, 2]
        ee = u.ee_poses()  # [B, 2, 7]
        base = torch.stack([a.robot.pose.p for a in u.agent.agents], 1)
        dist = torch.linalg.norm(pos[:, None] - ee[:, :, None, :3], dim=-1)  # [B, 2, L]
        near, nearest = dist.min(-1)
        held = (width > HOLD_WIDTH[0]) & (width < HOLD_WIDTH[1]) & (near < HOLD_DIST)  # [B, 2]
        in_goal = u.tip_to_goal() < u.goal_radius * self.goal_margin

        # the active arm: a holding arm (the one nearer the tip if both), else the one reaching nearest the tip
        best = self._reach_best(u, pos)  # [B, 2]
        link_of = pos[ar[:, None], best.clamp_min(0)]  # [B, 2, 3]
        d_best = torch.linalg.norm(ee[..., :2] - link_of[..., :2], dim=-1)
        by_reach = torch.where(
            best[:, 0] != best[:, 1], (best[:, 1] > best[:, 0]).long(), (d_best[:, 1] < d_best[:, 0]).long()
        )
        holding = held.any(-1)
        self._phase = holding.long()
        by_hold = torch.where(held.all(-1), (nearest[:, 1] > nearest[:, 0]).long(), held[:, 1].long())
        arm = torch.where(holding, by_hold, by_reach)
        other = 1 - arm
        e = ee[ar, arm]  # [B, 7]
        w = width[ar, arm]

        # -- holding: lift, pull, release at the target
        j = nearest[ar, arm]
        sign = torch.where(arm == 0, 1.0, -1.0)
        goal = u.goal_pos.clone()
        goal[:, 2] = self.carry_z
        inter = torch.stack(
            [torch.full_like(sign, self.pull_to[0]), sign * self.pull_to[1], torch.full_like(sign, self.carry_z)], -1
        )
        pull_target = torch.where((j == n - 1)[:, None], goal, inter)
        low = e[:, 2] < self.carry_z - 0.01
        lift = e[:, :3].clone()
        lift[:, 2] = self.carry_z
        at_target = torch.linalg.norm(e[:, :3] - pull_target, dim=-1) < self.release_tol
        hold_pos = torch.where(low[:, None], lift, pull_target)
        hold_grip = torch.where(at_target | in_goal, 1.0, -1.0)
        hold_speed = torch.where(low, torch.full_like(sign, self.slow), torch.full_like(sign, self.pull_speed))

        # -- approaching: hover, descend open, close at grasp height; a close on nothing opens while rising
        g = best[ar, arm].clamp_min(0)
        gp = pos[ar, g]
        grasp_rot = top_down_rot(u.rope.link_directions(poses)[ar, g], gp - base[ar, arm])
        dxy = torch.linalg.norm(e[:, :2] - gp[:, :2], dim=-1)
        dz = e[:, 2] - gp[:, 2]
        missed = w < HOLD_WIDTH[0]
        at_grasp = (dxy < self.xy_tol) & (dz < self.grasp_band)
        hover = gp.clone()
        hover[:, 2] = self.hover_z
        opening = ~missed & ~at_grasp & (w < 0.07)  # fingers not yet open: wait above the rope
        appr_pos = torch.where((dxy < self.xy_tol)[:, None] & ~opening[:, None] & ~missed[:, None], gp, hover)
        appr_pos = torch.where(at_grasp[:, None] & ~missed[:, None], e[:, :3], appr_pos)
        appr_grip = torch.where(at_grasp & ~missed, -1.0, 1.0)
        descending = (dxy < self.xy_tol) & ~opening & ~missed
        slow, fast = torch.full_like(sign, self.slow), torch.full_like(sign, self.fast)
        appr_speed = torch.where(descending | at_grasp, slow, fast)
        blocked = torch.linalg.norm(ee[ar, other, :2] - gp[:, :2], dim=-1) < self.clearance
        appr_speed = torch.where(blocked, torch.zeros_like(appr_speed), appr_speed)
        self.misses += int((missed & ~holding).sum())

        act_pos = torch.where(holding[:, None], hold_pos, appr_pos)
        act_grip = torch.where(holding, hold_grip, appr_grip)
        act_speed = torch.where(holding, hold_speed, appr_speed)
        act_rot = torch.where(holding[:, None, None], quaternion_to_matrix(e[:, 3:]), grasp_rot)
        done = in_goal & ~holding  # the tip is in: both arms withdraw
        withdraw = torch.cat([e[:, :2], torch.full_like(e[:, :1], self.retreat_z + 0.03)], 1)
        act_pos = torch.where(done[:, None], withdraw, act_pos)
        act_grip = torch.where(done, 1.0, act_grip)

        # -- the other arm: rise clear, then home
        o = ee[ar, other]
        hx, hy, hz = self.home
        osign = torch.where(other == 0, 1.0, -1.0)
        home = torch.stack([torch.full_like(osign, hx), osign * hy, torch.full_like(osign, hz)], -1)
        rise = o[:, :3].clone()
        rise[:, 2] = self.retreat_z + 0.03
        o_pos = torch.where((o[:, 2] < self.retreat_z)[:, None], rise, home)
        down = top_down_rot(torch.tensor([[0.0, 1.0, 0.0]], device=dev).expand(b, 3))

        target_pos = torch.empty((b, 2, 3), device=dev)
        target_pos[ar, arm] = act_pos
        target_pos[ar, other] = o_pos
        rot = torch.empty((b, 2, 3, 3), device=dev)
        rot[ar, arm] = act_rot
        rot[ar, other] = down
        grip = torch.ones((b, 2), device=dev)
        grip[ar, arm] = act_grip
        speed = torch.full((b, 2), self.fast, device=dev)
        speed[ar, arm] = act_speed
        return self.controller(env, pose_from_rot(target_pos, rot), grip, speed)


def drive(episodes: int, seed: int, out: Path | None = None, max_steps: int = 500, **expert_kw) -> list[dict]:
    """Run the expert alone from `episodes` nominal starts: success, steps, misses per trial (each row appended
    to `out` as it finishes, so a killed run keeps its trials; a blown-up rope ends its trial as a failure)."""
    from topovla_ms.tasks import make_env

    env = make_env("rope_pulling", num_envs=1, obs_mode="none", sim_backend="physx_cpu")
    expert = ReactiveRopeExpert(**expert_kw)
    rows = []
    if out is not None:
        out.write_text("")
    for i in range(episodes):
        _, info = env.reset(seed=seed + i)
        expert.reset(env)
        d0, ok, steps = float(info["tip_to_goal"]), False, 0
        dmin, blown_up = d0, False
        while steps < max_steps and not ok:
            if not torch.isfinite(env.unwrapped.rope.centreline()).all():  # the rope's sim state blew up: a failure
                blown_up = True
                break
            _, _, _, _, info = env.step(expert.act(env))
            steps += 1
            ok = bool(info["success"])
            dmin = min(dmin, float(info["tip_to_goal"]))
        rows.append(dict(seed=seed + i, success=ok, steps=steps, misses=expert.misses, tip_start=d0, tip_min=dmin,
                         blown_up=blown_up))  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
        if out is not None:
            with out.open("a") as f:
                f.write(json.dumps(rows[-1]) + "\n")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=100_000, help="first seed (default: the validation block)")
    p.add_argument("--out", type=Path, help="write the trials here (jsonl)")
    p.add_argument("--collect-to", type=Path, help="record image demonstrations into this dataset folder instead")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument(
        "--xy-tol", type=float, help=f"descend / close within this xy error (m; default {ReactiveRopeExpert.xy_tol})"
    )
    p.add_argument(
        "--grasp-band", type=float, help=f"close this far above the link (m; default {ReactiveRopeExpert.grasp_band})"
    )
    a = p.parse_args()
    if a.episodes < 1 or a.image_size < 1:
        p.error(f"--episodes and --image-size must be >= 1, got {a.episodes} and {a.image_size}")
    try:
        ReactiveRopeExpert(a.xy_tol, a.grasp_band)
    except ValueError as e:
        p.error(str(e))
    if a.collect_to is not None:
        from topovla_ms.collect import CollectConfig, collect
        from topovla_ms.config import load_config

        root = Path(__file__).resolve().parents[3]
        overrides = dict(episodes=a.episodes, seed=a.seed, out=str(a.collect_to), resume=True, progress=False,
                         image_size=[a.image_size, a.image_size])  # fmt: skip
        cfg = load_config(CollectConfig, root / "configs/collect/rope_pulling.yaml", overrides)
        s = collect(cfg, oracle_factory=lambda env: ReactiveRopeExpert(a.xy_tol, a.grasp_band))
        print(f"{s.total_successful}/{s.total_episodes} successful episodes in {a.collect_to}", file=sys.stderr)
        return
    rows = drive(a.episodes, a.seed, a.out, xy_tol=a.xy_tol, grasp_band=a.grasp_band)
    ok = sum(r["success"] for r in rows)
    print(f"{ok}/{len(rows)} successful", file=sys.stderr)


if __name__ == "__main__":
    main()
