"""Step rates of the topology tasks beside ManiSkill's PickCube-v1 and TwoRobotPickCube-v1, same run.

Reports, per env: state-only step (random actions), rgb step (observation rendered every step), reset,
and for our tasks the h^v computation (loop assembly + ``hv_signature``) and its share of a state step.
Then one scene-camera frame (update_render + capture + rgb read-back) at ``--frame-size`` of each task
with each ``--render-details`` beside PickCube-v1's camera at the same size, all envs built in one
process and timed in interleaved rounds, so machine load hits them alike.

    .venv/bin/python benchmarks/bench_tasks.py --steps 200 --rgb-steps 20
    .venv/bin/python benchmarks/bench_tasks.py --steps 0 --rgb-steps 0 --frames 40   # frames only
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from mani_skill.utils.registration import REGISTERED_ENVS

import topovla_ms.tasks as tasks

BASELINES = ("PickCube-v1", "TwoRobotPickCube-v1")


def _actions(env, n: int, gen: torch.Generator) -> list[torch.Tensor]:
    space = env.unwrapped.single_action_space
    if isinstance(space, gym.spaces.Dict):
        dim = sum(s.shape[-1] for s in space.values())
        keys = list(space.keys())
        sizes = [s.shape[-1] for s in space.values()]
        out = []
        for _ in range(n):
            a = torch.rand(1, dim, generator=gen) * 2 - 1
            out.append(dict(zip(keys, torch.split(a, sizes, -1))))
        return out
    return [torch.rand(1, space.shape[-1], generator=gen) * 2 - 1 for _ in range(n)]


def _time_steps(env, n: int, gen: torch.Generator) -> float:
    acts = _actions(env, n, gen)
    env.reset(seed=0)
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if bool(torch.as_tensor(term | trunc).any()):
            env.reset()
    return (time.perf_counter() - t) / n


def bench(env_id: str, steps: int, rgb_steps: int) -> dict:
    gen = torch.Generator().manual_seed(0)
    row = dict(env=env_id)
    env = gym.make(env_id, obs_mode="state", sim_backend="physx_cpu", num_envs=1)
    u = env.unwrapped
    env.reset(seed=0)
    t = time.perf_counter()
    for s in range(5):
        env.reset(seed=s)
    row["reset_ms"] = (time.perf_counter() - t) / 5 * 1e3
    row["state_step_ms"] = _time_steps(env, steps, gen) * 1e3
    if hasattr(u, "_hv_loops"):
        from topovla_ms.topology import hv_signature

        for _ in range(3):
            hv_signature(*u._hv_loops())
        t = time.perf_counter()
        for _ in range(steps):
            hv_signature(*u._hv_loops())
        row["hv_ms"] = (time.perf_counter() - t) / steps * 1e3
        row["hv_share"] = row["hv_ms"] / row["state_step_ms"]
    env.close()
    if rgb_steps > 0:
        env = gym.make(env_id, obs_mode="rgb", sim_backend="physx_cpu", num_envs=1)
        env.reset(seed=0)
        _time_steps(env, 2, gen)  # shader / pipeline warm-up
        row["rgb_step_ms"] = _time_steps(env, rgb_steps, gen) * 1e3
        env.close()
    return row


FRAME_BASELINE = "PickCube-v1"


def _frame(u) -> None:
    u.scene.update_render(update_sensors=True, update_human_render_cameras=False)
    for cam in u.scene.sensors.values():
        cam.capture()
    for cam in u.scene.sensors.values():
        cam.get_obs(rgb=True, depth=False, segmentation=False, position=False)


def _triangles(u) -> int:
    import sapien

    n = 0
    for e in u.scene.sub_scenes[0].entities:
        comp = e.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in [] if comp is None else comp.render_shapes:
            n += sum(len(p.triangles) for p in shape.parts)
    return n


def bench_frames(env_ids: list[str], size: int, frames: int, details: list[str], rounds: int = 8) -> list[dict]:
    """Median ms of one ``size`` x ``size`` camera frame per (env, render detail), interleaved rounds."""
    import numpy as np

    envs = []
    for env_id in env_ids:
        ours = env_id.startswith("Topo")
        for detail in details if ours else ["-"]:
            kw = (
                dict(camera_width=size, camera_height=size, render_detail=detail)
                if ours
                else dict(sensor_configs=dict(width=size, height=size))
            )
            env = gym.make(env_id, obs_mode="rgb", sim_backend="physx_cpu", num_envs=1, **kw)
            env.reset(seed=0)
            for _ in range(3):  # shader / pipeline warm-up
                _frame(env.unwrapped)
            envs.append((dict(env=env_id, detail=detail, triangles=_triangles(env.unwrapped), times=[]), env))
    per_round = max(1, frames // rounds)
    for _ in range(rounds):
        for row, env in envs:
            for _ in range(per_round):
                t = time.perf_counter()
                _frame(env.unwrapped)
                row["times"].append(time.perf_counter() - t)
    rows = []
    for row, env in envs:
        env.close()
        row["frame_ms"] = float(np.median(row.pop("times"))) * 1e3
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200, help="state-only steps per env")
    ap.add_argument("--rgb-steps", type=int, default=20, help="rgb steps per env (0 skips rendering)")
    ap.add_argument("--envs", nargs="*", default=None, help="env ids (default: our registered tasks + baselines)")
    ap.add_argument("--frames", type=int, default=40, help="camera frames per env and render detail (0 skips)")
    ap.add_argument("--frame-size", type=int, default=128, help="camera frame side (px)")
    ap.add_argument("--render-details", nargs="+", default=["full", "low"], help="our tasks' render_detail values")
    args = ap.parse_args()
    torch.set_num_threads(1)
    envs = args.envs or [i for i in tasks.TASKS.values() if i in REGISTERED_ENVS] + list(BASELINES)
    if args.steps > 0:
        _step_table([bench(e, args.steps, args.rgb_steps) for e in envs])
    if args.frames > 0:
        frame_envs = [e for e in envs if e.startswith("Topo")] + [FRAME_BASELINE]
        rows = bench_frames(frame_envs, args.frame_size, args.frames, args.render_details)
        ref = next(r["frame_ms"] for r in rows if r["env"] == FRAME_BASELINE)
        print(f"\n{args.frame_size}x{args.frame_size} scene-camera frame, median of {args.frames} (interleaved rounds)")
        print(f"| env | render_detail | triangles in the scene | frame | / {FRAME_BASELINE} |")
        print("| --- | --- | --- | --- | --- |")
        for r in rows:
            print(
                f"| {r['env']} | {r['detail']} | {r['triangles']:,} | {r['frame_ms']:.1f} ms "
                f"| {r['frame_ms'] / ref:.2f}x |"
            )


def _step_table(rows: list[dict]) -> None:
    ref = next((r["state_step_ms"] for r in rows if r["env"] == "TwoRobotPickCube-v1"), None)
    print("| env | reset | state step | rgb step | h^v | h^v share | state step / TwoRobotPickCube |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        hv = f"{r['hv_ms']:.2f} ms" if "hv_ms" in r else "-"
        share = f"{100 * r['hv_share']:.1f}%" if "hv_share" in r else "-"
        rgb = f"{r['rgb_step_ms']:.0f} ms" if "rgb_step_ms" in r else "-"
        rel = f"{r['state_step_ms'] / ref:.2f}x" if ref else "-"
        print(f"| {r['env']} | {r['reset_ms']:.0f} ms | {r['state_step_ms']:.2f} ms | {rgb} | {hv} | {share} | {rel} |")


if __name__ == "__main__":
    main()
