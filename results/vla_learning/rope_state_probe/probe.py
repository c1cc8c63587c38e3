"""Is Rope Pulling learnable from the pipeline's 40 demonstrations at all? (issue 13)

A privileged-state behaviour-cloning probe: an MLP from the robot state (32), the rope's 25 centreline
points (both ends and every joint, from the recorded rope state) and the goal centre to a 10-step action
chunk, trained on the same D_nominal as Rope's pi_base and rolled out with receding-horizon chunks on
validation nominal starts, no camera. If this policy pulls the rope, the images are what pi_base lacks (a
view, a resolution, an encoder); if it does not either, the demonstrations (count, horizon, modes) are.

    python results/vla_learning/rope_state_probe/probe.py --data DIR --out DIR [--steps N] [--trials N]
    python results/vla_learning/rope_state_probe/probe.py --collect 160 --out DIR   # more demonstrations

`--collect N` records N oracle episodes (seeds 0..N-1 of the collect block, the first 40 the pipeline's
seed-0 ones) without the camera, cached in `DIR/../demos_<N>.npz`, instead of reading `--data`. Every
first gripper close of a trial is logged with the TCP's offset from the nearest rope point (`grasps`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import h5py
import numpy as np
import torch
from torch import nn

from topovla_ms.tasks.rope import chain_centreline
from topovla_ms.tasks.rope_pulling import TopoRopePullingEnv

CHUNK = 10
ROPE = TopoRopePullingEnv.rope_config


def load(data: Path, points: bool) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    xs, ys, lengths = [], [], []
    for f in sorted(data.glob("ep_*.h5")):
        with h5py.File(f) as h:
            t = h["traj_0"]
            act = t["actions"][:]
            n = len(act)
            feats = [t["obs/state"][:n]]
            feats.append(t["env_states/actors/goal_region"][:n, :2])
            if points:
                rope = torch.from_numpy(t["env_states/articulations/rope"][:n])
                line = chain_centreline(rope[:, :7], rope[:, 13 : 13 + ROPE.num_joints], ROPE)
                feats.append(line.reshape(n, -1).numpy())
            x = np.concatenate(feats, 1)
            # chunk targets, padded with the last action (the episode's end holds still)
            pad = np.concatenate([act, np.repeat(act[-1:], CHUNK, 0)], 0)
            y = np.stack([pad[i : i + CHUNK] for i in range(n)]).reshape(n, -1)
            xs.append(x)
            ys.append(y)
            lengths.append(n)
    return torch.from_numpy(np.concatenate(xs)).float(), torch.from_numpy(np.concatenate(ys)).float(), lengths


def collect(n: int, cache: Path, points: bool) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Oracle demonstrations, states only (no rendering): features and chunk targets as `load` makes them."""
    from topovla_ms.planning.oracle import make_oracle
    from topovla_ms.tasks import make_env

    if cache.is_file():
        z = np.load(cache)
        if "lengths" not in z:
            raise SystemExit(f"{cache} predates episode lengths (needed by --history): delete it to re-collect")
        return torch.from_numpy(z["x"]), torch.from_numpy(z["y"]), z["lengths"].tolist()
    # a smaller cache of the same kind (seeds 0..m-1) is extended, not re-collected
    tag = cache.name.removeprefix(f"demos_{n}")
    sizes = [(f.name[6:].removesuffix(tag), f) for f in cache.parent.glob(f"demos_*{tag}")]
    smaller = sorted((int(m), f) for m, f in sizes if m.isdigit() and int(m) < n)
    xs, ys, lengths, ok, first = [], [], [], 0, 0
    if smaller:
        first, f = smaller[-1]
        z = np.load(f)
        if "lengths" in z:
            xs, ys, lengths, ok = [z["x"]], [z["y"]], z["lengths"].tolist(), int(z["demonstrations"])
            print(f"extending {f.name}: seeds {first}..{n - 1}", flush=True)
        else:
            first = 0
    env = make_env("rope_pulling", num_envs=1, obs_mode="none", sim_backend="physx_cpu")
    u = env.unwrapped
    for seed in range(first, n):
        env.reset(seed=seed)
        oracle = make_oracle(env)
        oracle.reset(env)
        fx, acts, success = [], [], False
        for _ in range(500):
            f = features(u, points)
            a = oracle.act(env)
            fx.append(f[0])
            acts.append(a.reshape(-1).cpu())
            _, _, term, trunc, info = env.step(a)
            success = bool(info["success"])
            if bool(term) or bool(trunc) or bool(torch.as_tensor(oracle.done).all()):
                break
        if not success:
            continue
        ok += 1
        act = torch.stack(acts).numpy()
        pad = np.concatenate([act, np.repeat(act[-1:], CHUNK, 0)], 0)
        xs.append(torch.stack(fx).numpy())
        ys.append(np.stack([pad[i : i + CHUNK] for i in range(len(act))]).reshape(len(act), -1))
        lengths.append(len(act))
        print(f"demo {seed}: {len(act)} steps ({ok} successful)", flush=True)
    x, y = np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)
    np.savez(cache, x=x, y=y, demonstrations=ok, lengths=np.array(lengths))
    return torch.from_numpy(x), torch.from_numpy(y), lengths


def features(u, points: bool) -> torch.Tensor:
    f = [u.robot_state().float(), u.goal_pos[:, :2].float()]
    if points:
        f.append(u.rope.centreline().reshape(u.num_envs, -1).float())
    return torch.cat(f, 1).cpu()


STATE = 32
"""The robot-state part of the features (both arms' joints and TCP poses); the history repeats it."""


def with_context(x: torch.Tensor, y: torch.Tensor, lengths: list[int], history: int, stride: int, prev_action: bool):
    """Append the robot state `stride`, 2 `stride`, .. `history` x `stride` steps back (clamped at the episode's
    first frame) and the previous action (zeros at the first frame): what a single frame does not show of
    the pull cycle's phase (opening or closing, rising or descending)."""
    if not history and not prev_action:
        return x
    out, start = [], 0
    for n in lengths:
        xe, ye = x[start : start + n], y[start : start + n]
        t = torch.arange(n)
        parts = [xe]
        for j in range(1, history + 1):
            parts.append(xe[(t - j * stride).clamp_min(0), :STATE])
        if prev_action:
            prev = torch.cat([torch.zeros(1, 14), ye[:-1, :14]])
            parts.append(prev)
        out.append(torch.cat(parts, 1))
        start += n
    if start != len(x):
        raise ValueError(f"episode lengths sum to {start}, the features have {len(x)} rows")
    return torch.cat(out)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data", type=Path)
    p.add_argument("--collect", type=int, default=0, help="record this many state-only oracle demos instead")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--execute", type=int, default=5, help="actions run per predicted chunk")
    p.add_argument("--no-points", action="store_true", help="robot state + goal only (the rope unseen)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--history", type=int, default=0, help="past robot states appended to the input")
    p.add_argument("--stride", type=int, default=5, help="steps between the past states")
    p.add_argument("--prev-action", action="store_true", help="append the previously executed action")
    p.add_argument("--eval-only", action="store_true", help="load OUT/probe.pt instead of training")
    a = p.parse_args()
    if not a.collect and (a.data is None or not any(a.data.glob("ep_*.h5"))):
        p.error(f"--data must be a dataset folder with ep_*.h5 episodes (got {a.data}), or pass --collect N")
    if a.history < 0 or a.stride < 1 or a.execute < 1 or a.execute > CHUNK:
        p.error(f"--history >= 0, --stride >= 1 and 1 <= --execute <= {CHUNK} required")
    if a.eval_only and not (a.out / "probe.pt").is_file():
        p.error(f"--eval-only needs {a.out / 'probe.pt'} from an earlier run")
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    points = not a.no_points
    a.out.mkdir(parents=True, exist_ok=True)

    if a.collect:
        x, y, lengths = collect(
            a.collect, a.out.parent / f"demos_{a.collect}{'' if points else '_nopoints'}.npz", points
        )
        n_demos = int(np.load(a.out.parent / f"demos_{a.collect}{'' if points else '_nopoints'}.npz")["demonstrations"])
    else:
        x, y, lengths = load(a.data, points)
        n_demos = len(list(a.data.glob("ep_*.h5")))
    x = with_context(x, y, lengths, a.history, a.stride, a.prev_action)
    xm, xs = x.mean(0), x.std(0).clamp_min(1e-3)
    ym, ys = y.mean(0), y.std(0).clamp_min(1e-3)
    xn, yn = (x - xm) / xs, (y - ym) / ys
    net = nn.Sequential(
        nn.Linear(x.shape[1], 512), nn.GELU(), nn.Linear(512, 512), nn.GELU(),
        nn.Linear(512, 512), nn.GELU(), nn.Linear(512, y.shape[1]),
    )  # fmt: skip
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps)
    t0 = time.time()
    loss = torch.tensor(float("nan"))
    if a.eval_only:
        saved = torch.load(a.out / "probe.pt")
        net.load_state_dict(saved["net"])
    for step in range(0 if a.eval_only else a.steps):
        idx = torch.randint(0, len(xn), (256,))
        xb = xn[idx] + 0.05 * torch.randn_like(xn[idx])  # small input noise: the rollouts drift off the demos
        loss = nn.functional.mse_loss(net(xb), yn[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 2000 == 0 or step == a.steps - 1:
            print(f"step {step} loss {loss.item():.4f}", flush=True)
    train_s = time.time() - t0
    if not a.eval_only:
        torch.save(dict(net=net.state_dict(), xm=xm, xs=xs, ym=ym, ys=ys), a.out / "probe.pt")

    from topovla_ms.splits import first_seed
    from topovla_ms.tasks import make_env

    env = make_env("rope_pulling", num_envs=1, obs_mode="none", sim_backend="physx_cpu")
    u = env.unwrapped
    s0 = first_seed("evaluate", "val")
    rows = []
    net.eval()
    for i in range(a.trials):
        _, info = env.reset(seed=s0 + i)
        d0 = float(info["tip_to_goal"])
        dmin, steps, ok = d0, 0, False
        closed = torch.zeros(2, dtype=torch.bool)
        grasps = []
        blown_up = False
        past = [features(u, points)[0, :STATE]]  # robot state after every executed step, for --history
        prev = torch.zeros(14)
        while steps < 500 and not ok:
            f = features(u, points)
            if not torch.isfinite(f).all():  # the rope's sim state blew up (a failure, counted as such)
                blown_up = True
                break
            ctx = [past[max(len(past) - 1 - j * a.stride, 0)] for j in range(1, a.history + 1)]
            ctx += [prev] if a.prev_action else []
            f = torch.cat([f, *(c[None] for c in ctx)], 1)
            with torch.no_grad():
                chunk = (net((f - xm) / xs) * ys + ym).reshape(CHUNK, 14)
            for act in chunk[: a.execute]:
                now = act[[6, 13]] < 0
                for arm in torch.nonzero(now & ~closed).reshape(-1).tolist():  # a close command: where is the TCP?
                    tcp = u.ee_poses()[0, arm, :3]
                    line = u.rope.centreline()[0]
                    k = int(torch.linalg.norm(line[:, :2] - tcp[:2], dim=-1).argmin())
                    grasps.append(dict(step=steps, arm=arm, dxy=float(torch.linalg.norm(line[k, :2] - tcp[:2])),
                                       dz=float(tcp[2] - line[k, 2])))  # fmt: skip
                closed = now
                _, _, _, _, info = env.step(act[None])
                steps += 1
                past.append(u.robot_state().float().cpu()[0])
                prev = act
                dmin = min(dmin, float(info["tip_to_goal"]))
                ok = bool(info["success"])
                if ok or steps >= 500:
                    break
        row = dict(seed=s0 + i, success=ok, steps=steps, tip_start=d0, tip_min=dmin, blown_up=blown_up)
        rows.append({**row, "grasps": grasps})
        print(json.dumps(rows[-1]), flush=True)
    n_ok = sum(r["success"] for r in rows)
    summary = dict(
        inputs="state+goal+rope_points" if points else "state+goal",
        demonstrations=n_demos,
        frames=len(x),
        steps=a.steps,
        execute=a.execute,
        history=a.history,
        stride=a.stride,
        prev_action=a.prev_action,
        train_s=round(train_s, 1),
        split="val",
        trials=a.trials,
        successes=n_ok,
        success=n_ok / a.trials,
        mean_tip_progress=float(np.mean([r["tip_start"] - r["tip_min"] for r in rows])),
        final_loss=loss.item(),
    )
    (a.out / "summary.json").write_text(json.dumps(summary, indent=1))
    (a.out / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
