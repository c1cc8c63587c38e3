"""Where does a Box Pickup policy stall? One JSON line per trial, for reading the failure without videos.

    python benchmarks/box_lift_diagnostic.py --method ours-gt:VLA --seeds 100000 100020 --mismatch-prob 1.0 > d.jsonl
    python benchmarks/box_lift_diagnostic.py --summarize d.jsonl ...     # one line of counts per file

Per trial (the evaluation's own rollout, validation seeds by default, 128 px camera): the step h* was
reached; per arm (0 left, 1 right) the first step its TCP came within `--tol` of its pre-grasp point (12 cm
in front of the handle) and of its insert point (through the handle), its nearest and final distance to
the insert point and the step of the nearest (points fixed at the start: a pushed box moves them), the
first step and the number of steps its gripper was closed inside its handle; the first step the box was
lifted high enough; the first step it was shifted 1 cm or tilted 5 degrees, its largest xy shift and rise
(cm) and tilt (degrees). Success needs both grippers in their handles at once, the box lifted and h*. A
trial whose arms reach the pre-grasp but never the insert stalls in front of the handles; one with one
gripper held for long and a tilted box was lifted on one side; a box moved before the second gripper got
in had its handle pushed away from it.
"""

from __future__ import annotations

import argparse
import json

import torch

from topovla_ms.evaluate import EvalConfig, load_method, make_env, parse_method, rollout
from topovla_ms.planning.box_pickup_oracle import BoxPickupOracle


def _targets(u) -> tuple[torch.Tensor, torch.Tensor]:
    """`[2, 3]` pre-grasp and insert points of env 0, as the oracle computes them."""
    centres = u.grasp_points()[0]
    fwd = u.handle_target_rotation()[0][..., 2]
    return centres - BoxPickupOracle.pre_grasp_offset * fwd, centres + BoxPickupOracle.insert_depth * fwd


def _tilt(q: torch.Tensor) -> torch.Tensor:
    """Angle (rad) between the body z axis of wxyz quaternions `[..., 4]` and the world z axis."""
    w, x, y, z = q.unbind(-1)
    return torch.arccos((1 - 2 * (x * x + y * y)).clamp(-1, 1))


def _first(mask: torch.Tensor) -> int | None:
    idx = torch.nonzero(mask).flatten()
    return int(idx[0]) + 1 if len(idx) else None


def summarize(path: str) -> str:
    """Counts of a diagnostic file: where the failed trials' grippers got to."""
    rows = [json.loads(line) for line in open(path) if line.strip()]
    fails = [r for r in rows if not r["success"]]
    held = lambda r, a: r["held_steps"][a] > 0
    n = lambda f: sum(1 for r in fails if f(r))
    return (
        f"{path}: {len(rows)} trials, {len(rows) - len(fails)} succeeded; of the {len(fails)} failures: "
        f"both grippers held at some step {n(lambda r: held(r, 0) and held(r, 1))}, only the right "
        f"{n(lambda r: held(r, 1) and not held(r, 0))}, only the left {n(lambda r: held(r, 0) and not held(r, 1))}, "
        f"neither {n(lambda r: not held(r, 0) and not held(r, 1))}; box lifted {n(lambda r: r['lifted_step'])}, "
        f"tilted > 15 deg {n(lambda r: r['box_tilt_deg'] > 15)}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--summarize", nargs="+", metavar="JSONL", help="print counts of these diagnostic files and exit")
    p.add_argument("--method", help="as `topovla evaluate --method`, e.g. ours-gt:<vla>")
    p.add_argument("--seeds", type=int, nargs=2, default=(100000, 100020), metavar=("FIRST", "END"))
    p.add_argument("--mismatch-prob", type=float, default=1.0)
    p.add_argument("--tol", type=float, default=0.02, help="m: how near counts as reached")
    p.add_argument("--gt-candidates", type=int, default=4, help="ours-gt: the prompter's correction candidates")
    args = p.parse_args()
    if args.summarize:
        for path in args.summarize:
            try:
                print(summarize(path))
            except (OSError, ValueError, KeyError) as e:  # missing, unreadable or not a diagnostic file
                p.error(f"--summarize {path}: {e!r}")
        return
    if not args.method:
        p.error("--method is required (or --summarize)")
    if args.seeds[0] >= args.seeds[1]:
        p.error(f"--seeds FIRST END needs FIRST < END, got {args.seeds}")
    try:
        spec = parse_method(args.method)
        spec.check_checkpoints()
    except (OSError, ValueError) as e:
        p.error(str(e))
    torch.set_num_threads(1)
    cfg = EvalConfig(task="box_pickup", mismatch_prob=args.mismatch_prob, image_size=128)
    env = make_env(cfg)
    method = load_method(spec, env, {"num_candidates": args.gt_candidates})
    u = env.unwrapped
    for seed in range(*args.seeds):
        tcps: list[torch.Tensor] = []
        hvs: list[int] = []
        targets: list[torch.Tensor] = []
        box: list[torch.Tensor] = []
        held: list[torch.Tensor] = []  # [2] per step: gripper closed inside its handle
        lifted: list[bool] = []

        def log(env, info) -> None:
            if not targets:
                targets.extend(_targets(u))  # before the box moves
            tcps.append(u.ee_poses()[0, :, :3].cpu().clone())
            box.append(u.box.pose.raw_pose[0].cpu().clone())
            held.append(info["grasp_held"][0].cpu().clone())
            lifted.append(bool(info["is_lifted"][0]))
            hvs.append(int(info["hv"][0]))

        (res,), _, _ = rollout(env, method, [seed], on_step=log)
        pre, ins = targets
        bp = torch.stack(box)  # [T, 7] box poses
        path = torch.stack(tcps)  # [T, 2, 3]
        d_pre = (path - pre).norm(dim=-1)
        d_ins = (path - ins).norm(dim=-1)
        row = dict(
            seed=seed,
            success=res.success,
            mismatched=res.mismatched_start,
            steps=len(tcps),
            h_star_step=_first(torch.tensor(hvs) == res.h_star),
            pre_grasp_step=[_first(d_pre[:, a] < args.tol) for a in (0, 1)],
            insert_step=[_first(d_ins[:, a] < args.tol) for a in (0, 1)],
            insert_dist_end=[round(float(d_ins[-1, a]), 3) for a in (0, 1)],
            insert_dist_min=[round(float(d_ins[:, a].min()), 3) for a in (0, 1)],
            lifted_step=_first(torch.tensor(lifted)),
            held_steps=[int(h) for h in torch.stack(held).sum(0)],
            held_step=[_first(torch.stack(held)[:, a]) for a in (0, 1)],
            insert_nearest_step=[int(d_ins[:, a].argmin()) + 1 for a in (0, 1)],
            box_moved_step=_first(((bp[:, :2] - bp[0, :2]).norm(dim=-1) > 0.01) | (_tilt(bp[:, 3:]) > 0.087)),
            box_shift_cm=round(100 * float((bp[:, :2] - bp[0, :2]).norm(dim=-1).max()), 1),
            box_rise_cm=round(100 * float((bp[:, 2] - bp[0, 2]).max()), 1),
            box_tilt_deg=round(float(_tilt(bp[:, 3:]).max().rad2deg()), 1),
        )
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
