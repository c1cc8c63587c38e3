"""Planning benchmark: JT-RRT success rate and time on fixed Box Pickup / Cable Threading correction
queries, and batched IK throughput. No simulator: the scenes are the primitive worlds of
`topovla_ms.planning.worlds` with the task classes' default geometry.

    .venv/bin/python benchmarks/bench_planning.py --queries 10

Box Pickup: the right TCP starts through the gate (between the posts, past the gate plane, as
`TopoBoxPickupEnv` places it for h^v_0 = 1); the goal is outside the right post in front of its handle.
Cable Threading: the right TCP (holding the tip) starts pulled back 12 cm out of the ring; the goal is
2 cm through the ring centre, gripper along the ring axis.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from topovla_ms.planning.collision import CollisionChecker, CollisionConfig, CollisionWorld
from topovla_ms.planning.ik import IKConfig, solve_ik
from topovla_ms.planning.kinematics import PandaKinematics, matrix_to_quat
from topovla_ms.planning.rrt import JTRRTConfig, JTRRTPlanner
from topovla_ms.planning.worlds import BimanualLayout, box_pickup_primitives, other_arm_obstacles, ring_primitives

FORWARD_SEED = torch.tensor([0.0, -0.2, 0.0, -2.225, 0.0, 3.596, 2.356])


def forward_quat(yaw: float) -> torch.Tensor:
    """TCP approach axis along world +x turned by `yaw` (the tasks' `forward_gripper_rot`)."""
    r = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    c, s = math.cos(yaw), math.sin(yaw)
    return matrix_to_quat(torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ r)


def _ik_start(kin, pos, quat, seed):
    r = solve_ik(kin, pos[None], quat[None], q_init=seed[None], config=IKConfig(num_seeds=16))
    return r.q[0] if bool(r.success[0]) else None


def box_pickup_queries(n: int, margin: float, seed: int = 0):
    """Geometry (layout, rack sizes, ranges) read from `TopoBoxPickupEnv`'s class attributes."""
    from topovla_ms.tasks.box_pickup import TopoBoxPickupEnv as E

    g = torch.Generator().manual_seed(seed)
    u = lambda a, b: a + (b - a) * float(torch.rand((), generator=g))
    lay = BimanualLayout.from_env_class(E)
    out = []
    for i in range(n):
        gx = u(*E.gate_x_range)
        p, zc = E.rack_half_widths[i % len(E.rack_half_widths)], E.rack_heights[i % len(E.rack_heights)]
        bx, by, yaw = gx + u(*E.box_gap_range), u(*E.box_y_range), u(*E.box_yaw_range)
        kin = PandaKinematics(lay.base_pose(1))
        kin_l = PandaKinematics(lay.base_pose(0))
        q_left = _ik_start(
            kin_l, torch.tensor([gx - u(0.08, 0.18), 0.35, u(0.18, 0.32)]), forward_quat(0.0), FORWARD_SEED
        )
        tgt = torch.tensor(
            [gx + u(0.05, 0.09), -(p - 0.06) + u(0, p - 0.05), u(0.12, zc - 0.13)]
        )  # as the env's mismatch
        base = lay.base_pose(1)[:3]
        yw = math.atan2(float(tgt[1] - base[1]), float(tgt[0] - base[0]))
        s0 = FORWARD_SEED.clone()
        s0[0] = yw
        q0 = _ik_start(kin, tgt, forward_quat(yw), s0)
        if q0 is None or q_left is None:
            continue
        prims = (
            lay.primitives()
            + box_pickup_primitives(
                gx,
                p,
                zc,
                (bx, by, yaw),
                post_half=E.post_half,
                box_half_size=E.box_half_size,
                handle_outer_y=E.handle_outer_y,
                handle_bottom_z=E.handle_bottom_z,
                handle_top_z=E.handle_top_z,
                bar_half=E.bar_half,
                bar_half_depth=E.bar_half_depth,
            )
            + other_arm_obstacles(lay, 0, q_left)
        )
        cc = CollisionChecker(kin, CollisionWorld(prims), config=CollisionConfig(margin=margin))
        # in front of the right handle's opening, outside the right post
        y_handle = (E.box_half_size[1] + E.handle_outer_y - E.bar_half) / 2
        z_handle = E.box_half_size[2] + (E.handle_bottom_z + E.handle_top_z) / 2
        goal = torch.tensor([gx - 0.08, by - y_handle, z_handle])
        out.append((cc, q0, goal, forward_quat(0.0)))
    return out


def cable_threading_queries(n: int, margin: float, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    u = lambda a, b: a + (b - a) * float(torch.rand((), generator=g))
    lay = BimanualLayout()
    out = []
    for _ in range(n):
        center = torch.tensor([u(0.38, 0.46), u(-0.12, -0.04), u(0.18, 0.24)])
        yaw = u(-0.2, 0.2)
        axis = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
        kin = PandaKinematics(lay.base_pose(1))
        s0 = FORWARD_SEED.clone()
        s0[0] = math.atan2(float(center[1] + 0.35), float(center[0] + 0.18))
        q0 = _ik_start(kin, center - 0.12 * axis, forward_quat(yaw), s0)
        if q0 is None:
            continue
        ring = ring_primitives(center, axis, 0.09, 0.008, segments=20)
        cc = CollisionChecker(kin, CollisionWorld(lay.primitives() + ring), config=CollisionConfig(margin=margin))
        out.append((cc, q0, center + 0.02 * axis, forward_quat(yaw)))
    return out


def run_queries(name, queries, cfg: JTRRTConfig, oriented: bool):
    times, ok, lengths = [], 0, []
    for k, (cc, q0, goal, quat) in enumerate(queries):
        planner = JTRRTPlanner(cc, JTRRTConfig(**{**cfg.__dict__, "seed": k}))
        res = planner.plan(q0, goal, quat if oriented else None)
        times.append(res.time_s)
        if res.success:
            ok += 1
            lengths.append(res.ee_path_length())
    q = sorted(times)
    p95 = q[min(len(q) - 1, int(math.ceil(0.95 * len(q))) - 1)]
    print(
        f"{name:38s} n={len(queries):3d} success={ok / max(len(queries), 1):6.1%} "
        f"median={statistics.median(times):.2f}s p95={p95:.2f}s "
        f"ee_path={statistics.median(lengths) if lengths else float('nan'):.2f}m"
    )


def bench_ik(batch: int, seeds: int):
    kin = PandaKinematics()
    g = torch.Generator().manual_seed(0)
    q = kin.lower + (kin.upper - kin.lower) * torch.rand(batch, 7, generator=g)
    T = kin.tcp_pose(q)
    for oriented in (False, True):
        t = time.perf_counter()
        r = solve_ik(
            kin, T[:, :3, 3], matrix_to_quat(T[:, :3, :3]) if oriented else None, config=IKConfig(num_seeds=seeds)
        )
        dt = time.perf_counter() - t
        print(
            f"IK {'pose' if oriented else 'position':8s} batch={batch} seeds={seeds}: {batch / dt:8.1f} solves/s, "
            f"success={r.success.float().mean():.1%}, all within limits={bool(kin.within_limits(r.q).all())}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--time-limit", type=float, default=5.0)
    ap.add_argument("--margin", type=float, default=0.005)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = JTRRTConfig(time_limit_s=args.time_limit)
    bench_ik(256, 16)
    bp = box_pickup_queries(args.queries, args.margin)
    run_queries("box_pickup (position goal)", bp, cfg, oriented=False)
    run_queries("box_pickup (position + orientation)", bp, cfg, oriented=True)
    ct = cable_threading_queries(args.queries, args.margin)
    run_queries("cable_threading (position + orientation)", ct, cfg, oriented=True)


if __name__ == "__main__":
    main()
