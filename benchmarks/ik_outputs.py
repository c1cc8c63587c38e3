"""Record the IK outputs of this checkout on fixed queries, or compare two recordings bitwise.

Every reset state (the tasks' placer) and every Algorithm 1 correction (the planner's search) depends on
the IK's exact numbers, so a refactor of either must leave them bit for bit unchanged. Record with the old
checkout's interpreter, again with the new one, then compare:

    python benchmarks/ik_outputs.py record OLD.pt      # in the old checkout
    python benchmarks/ik_outputs.py record NEW.pt      # in the new one
    python benchmarks/ik_outputs.py compare OLD.pt NEW.pt
"""

from __future__ import annotations

import argparse
import sys

import torch


def record(path: str) -> int:
    from topovla_ms.planning.ik import IKConfig, solve_ik
    from topovla_ms.planning.kinematics import PandaKinematics, matrix_to_quat, panda_urdf_path
    from topovla_ms.tasks.scene import PANDA_FORWARD_SEED, PANDA_REST_QPOS, PandaIK, forward_gripper_rot

    g = torch.Generator().manual_seed(123)
    out: dict[str, tuple[torch.Tensor, ...]] = {}
    placer = PandaIK(panda_urdf_path())
    for name, seed0 in (("rest", PANDA_REST_QPOS[:7]), ("forward", PANDA_FORWARD_SEED)):
        seed = torch.tensor(seed0, dtype=torch.float32).repeat(200, 1)
        reachable = placer.fk(seed + 0.4 * torch.randn(200, 7, generator=g))
        out[f"placer_{name}_reachable"] = placer.solve(reachable[:, :3, 3], reachable[:, :3, :3], seed)
        box = torch.rand(200, 3, generator=g) * torch.tensor([1.4, 1.4, 1.0]) - torch.tensor([0.2, 0.7, 0.0])
        out[f"placer_{name}_box"] = placer.solve(box, forward_gripper_rot(200, "cpu"), seed)
    for dt in (torch.float32, torch.float64):
        kin = PandaKinematics(dtype=dt)
        T = kin.tcp_pose(kin.lower + (kin.upper - kin.lower) * torch.rand(40, 7, generator=g, dtype=dt))
        for oriented in (False, True):
            quat = matrix_to_quat(T[:, :3, :3]) if oriented else None
            for cfg in (
                IKConfig(),
                IKConfig(num_seeds=8, max_step=1.0, seed=3),
                IKConfig(num_seeds=4, seed_noise=0.1, seed=5),
            ):
                for q_init in (None, kin.rest_qpos):
                    r = solve_ik(kin, T[:, :3, 3], quat, q_init=q_init, config=cfg)
                    key = f"planner_{dt}_oriented{oriented}_seeds{cfg.num_seeds}_{cfg.seed}_init{q_init is not None}"
                    out[key] = (r.q, r.success, r.pos_error, r.rot_error, r.num_solutions)
        r = solve_ik(kin, T[:, :3, 3], None, config=IKConfig(num_seeds=6), valid_fn=lambda q: q[:, 0] > 0)
        out[f"planner_{dt}_valid_fn"] = (r.q, r.success, r.pos_error, r.rot_error, r.num_solutions)
    torch.save(out, path)
    print(f"{len(out)} cases -> {path}")
    return 0


def compare(a_path: str, b_path: str) -> int:
    a, b = torch.load(a_path), torch.load(b_path)
    if a.keys() != b.keys():
        print(f"different cases: {sorted(a.keys() ^ b.keys())}")
        return 1
    differ = [k for k in a if not all(torch.equal(x, y) for x, y in zip(a[k], b[k]))]
    for k in differ:
        worst = max((x.double() - y.double()).abs().max().item() for x, y in zip(a[k], b[k]))
        print(f"differs: {k} (max |diff| {worst:.3g})")
    print(f"{len(a)} cases, {len(a) - len(differ)} bitwise the same")
    return 1 if differ else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("record").add_argument("out")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = p.parse_args()
    return record(args.out) if args.cmd == "record" else compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
