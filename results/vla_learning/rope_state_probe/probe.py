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
from reactive import ReactiveRopeExpert  # this folder: on sys.path for the scripts here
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
            y = chunk_targets(act)
            xs.append(x)
            ys.append(y)
            lengths.append(n)
    return torch.from_numpy(np.concatenate(xs)).float(), torch.from_numpy(np.concatenate(ys)).float(), lengths


def collect(
    n: int, cache: Path, points: bool, expert: str = "oracle", dart: float = 0.0, **expert_kw
) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Oracle demonstrations, states only (no rendering): features and chunk targets as `load` makes them.

    `expert="reactive"` records `reactive.ReactiveRopeExpert` (a function of the state) instead of the
    scripted oracle; `expert_kw` are its tolerances (`xy_tol`, `grasp_band`). `dart > 0` injects Gaussian noise
    of that standard deviation into the executed position deltas (DART): the recorded labels stay the
    expert's clean actions, which then show how it recovers from states just off its own path."""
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
        oracle = make_oracle(env) if expert == "oracle" else ReactiveRopeExpert(**expert_kw)
        oracle.reset(env)
        fx, acts, success = [], [], False
        for _ in range(500):
            f = features(u, points)
            a = oracle.act(env)
            fx.append(f[0])
            acts.append(a.reshape(-1).cpu())
            if dart > 0:
                a = a.clone()
                a[:, POS_DIMS] = (a[:, POS_DIMS] + dart * torch.randn_like(a[:, POS_DIMS])).clamp(-1, 1)
            _, _, term, trunc, info = env.step(a)
            success = bool(info["success"])
            if bool(term) or bool(trunc) or bool(torch.as_tensor(oracle.done).all()):
                break
        if not success:
            continue
        ok += 1
        act = torch.stack(acts).numpy()
        xs.append(torch.stack(fx).numpy())
        ys.append(chunk_targets(act))
        lengths.append(len(act))
        print(f"demo {seed}: {len(act)} steps ({ok} successful)", flush=True)
    x, y = np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)
    tmp = cache.with_name(cache.name + ".tmp")  # written whole, then renamed: a crash leaves no half cache
    with open(tmp, "wb") as fh:
        np.savez(fh, x=x, y=y, demonstrations=ok, lengths=np.array(lengths))
    tmp.replace(cache)
    return torch.from_numpy(x), torch.from_numpy(y), lengths


def features(u, points: bool) -> torch.Tensor:
    f = [u.robot_state().float(), u.goal_pos[:, :2].float()]
    if points:
        f.append(u.rope.centreline().reshape(u.num_envs, -1).float())
    return torch.cat(f, 1).cpu()


STATE = 32
"""The robot-state part of the features (both arms' joints and TCP poses); the history repeats it."""
POS_DIMS = [0, 1, 2, 7, 8, 9]
"""The two arms' TCP position deltas in the 14-d action (what `--dart` perturbs)."""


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


class Stats:
    """Per-dimension normalisation of the features and the chunk targets (fixed by the first data set)."""

    def __init__(self, xm, xs, ym, ys):
        self.xm, self.xs, self.ym, self.ys = xm, xs, ym, ys

    @classmethod
    def of(cls, x: torch.Tensor, y: torch.Tensor) -> Stats:
        return cls(x.mean(0), x.std(0).clamp_min(1e-3), y.mean(0), y.std(0).clamp_min(1e-3))

    def normalise(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (x - self.xm) / self.xs, (y - self.ym) / self.ys


def make_net(d_in: int, d_out: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(d_in, 512), nn.GELU(), nn.Linear(512, 512), nn.GELU(),
        nn.Linear(512, 512), nn.GELU(), nn.Linear(512, d_out),
    )  # fmt: skip


GRIP_COLS = [k * 14 + d for k in range(CHUNK) for d in (6, 13)]
"""The gripper commands' columns in a flattened chunk target (what `--gripper-bce` classifies)."""


def fit(
    net: nn.Module,
    xn: torch.Tensor,
    yn: torch.Tensor,
    steps: int,
    lr: float = 1e-3,
    grip_open: torch.Tensor | None = None,
) -> tuple[torch.Tensor, float]:
    """MSE regression of the normalised chunks, AdamW + cosine schedule; (last loss, seconds).

    `grip_open` (`[N, len(GRIP_COLS)]` booleans) makes the gripper columns a classification (binary cross-entropy
    on their outputs as logits): a sharp open/close switch where a regression of it averages the two."""
    net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    t0 = time.time()
    loss = torch.tensor(float("nan"))
    regressed = torch.ones(yn.shape[1], dtype=torch.bool)  # the columns the MSE covers
    if grip_open is not None:
        regressed[GRIP_COLS] = False
    for step in range(steps):
        idx = torch.randint(0, len(xn), (256,))
        xb = xn[idx] + 0.05 * torch.randn_like(xn[idx])  # small input noise: the rollouts drift off the demos
        out = net(xb)
        if grip_open is None:
            loss = nn.functional.mse_loss(out, yn[idx])
        else:
            loss = nn.functional.mse_loss(
                out[:, regressed], yn[idx][:, regressed]
            ) + nn.functional.binary_cross_entropy_with_logits(out[:, GRIP_COLS], grip_open[idx].float())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 2000 == 0 or step == steps - 1:
            print(f"step {step} loss {loss.item():.4f}", flush=True)
    net.eval()
    return loss, time.time() - t0


class Policy:
    """The probe's receding-horizon controller: a chunk from the features, its first `execute` actions run."""

    def __init__(
        self, net, stats: Stats, points: bool, execute: int, history=0, stride=5, prev_action=False, gripper_bce=False
    ):
        self.net, self.stats, self.points, self.execute = net, stats, points, execute
        self.gripper_bce = gripper_bce
        self.history, self.stride, self.prev_action = history, stride, prev_action

    def chunk(self, f: torch.Tensor, past: list[torch.Tensor], prev: torch.Tensor) -> torch.Tensor:
        ctx = [past[max(len(past) - 1 - j * self.stride, 0)] for j in range(1, self.history + 1)]
        ctx += [prev] if self.prev_action else []
        f = torch.cat([f, *(c[None] for c in ctx)], 1)
        with torch.no_grad():
            out = self.net((f - self.stats.xm) / self.stats.xs)
            chunk = out * self.stats.ys + self.stats.ym
            if self.gripper_bce:
                chunk[:, GRIP_COLS] = torch.where(out[:, GRIP_COLS] > 0, 1.0, -1.0)
            return chunk.reshape(CHUNK, 14)


def rollout(env, policy: Policy, seed: int, expert=None, max_steps: int = 500, chunk_every: int = 0):
    """One closed-loop trial from `seed`: (its row, and with an `expert` the features and the expert's action at
    every visited state -- DAgger's labels -- else None).

    `chunk_every=k > 0` labels every k-th visited state with the expert's own chunk instead: the sim state is
    saved, the expert runs CHUNK steps from it, and the state is restored (`expert_chunk`); the labels are
    then `[n, CHUNK * 14]` chunk targets, not single actions."""
    u = env.unwrapped
    _, info = env.reset(seed=seed)
    if expert is not None:
        expert.reset(env)
    d0 = float(info["tip_to_goal"])
    dmin, steps, ok = d0, 0, False
    closed = torch.zeros(2, dtype=torch.bool)
    grasps, fx, labels = [], [], []
    blown_up = False
    past = [features(u, policy.points)[0, :STATE]]  # robot state after every executed step, for --history
    prev = torch.zeros(14)
    while steps < max_steps and not ok:
        f = features(u, policy.points)
        if not torch.isfinite(f).all():  # the rope's sim state blew up (a failure, counted as such)
            blown_up = True
            break
        chunk = policy.chunk(f, past, prev)
        for act in chunk[: policy.execute]:
            if expert is not None and (not chunk_every or steps % chunk_every == 0):
                g = features(u, policy.points)
                if not torch.isfinite(g).all():
                    blown_up = True
                    break
                fx.append(g[0])
                labels.append(expert_chunk(env, expert) if chunk_every else expert.act(env).reshape(-1).cpu())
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
            if ok or steps >= max_steps:
                break
        if blown_up:
            break
    row = dict(seed=seed, success=ok, steps=steps, tip_start=d0, tip_min=dmin, blown_up=blown_up, grasps=grasps)
    if expert is None:
        return row, None
    return row, (torch.stack(fx).numpy(), torch.stack(labels).numpy()) if fx else (None, None)


def expert_chunk(env, expert) -> torch.Tensor:
    """The expert's own next CHUNK actions from the current state, flattened; the sim state (and the step
    counter) is restored afterwards, so the trial goes on from where it was. For a state-feedback expert only:
    a scripted one's subgoal counter would advance."""
    u = env.unwrapped
    state, elapsed = u.get_state_dict(), u._elapsed_steps.clone()
    acts = []
    for _ in range(CHUNK):
        a = expert.act(env)
        acts.append(a.reshape(-1).cpu())
        u.step(a)
    u.set_state_dict(state)
    u._elapsed_steps[:] = elapsed
    return torch.cat(acts)


def chunk_targets(actions: np.ndarray) -> np.ndarray:
    """Per frame the next CHUNK actions, padded with the last (the episode's end holds still)."""
    pad = np.concatenate([actions, np.repeat(actions[-1:], CHUNK, 0)], 0)
    return np.stack([pad[i : i + CHUNK] for i in range(len(actions))]).reshape(len(actions), -1)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data", type=Path)
    p.add_argument("--collect", type=int, default=0, help="record this many state-only oracle demos instead")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument(
        "--expert",
        choices=("oracle", "reactive"),
        default="oracle",
        help="who demonstrates with --collect: the scripted oracle or reactive.py's state-feedback expert",
    )
    p.add_argument("--expert-xy-tol", type=float, help="reactive expert: descend / close within this xy error (m)")
    p.add_argument("--expert-grasp-band", type=float, help="reactive expert: close this far above the link (m)")
    p.add_argument("--dart", type=float, default=0.0, help="reactive expert: noise std on the executed position deltas")
    p.add_argument(
        "--gripper-bce", action="store_true", help="classify the gripper commands instead of regressing them"
    )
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
    loose = a.expert_xy_tol is not None or a.expert_grasp_band is not None
    if (loose or a.dart) and a.expert != "reactive":
        p.error("--expert-xy-tol / --expert-grasp-band / --dart need --expert reactive")
    if not a.dart >= 0:
        p.error(f"--dart must be >= 0, got {a.dart}")
    if loose:
        try:
            ReactiveRopeExpert(a.expert_xy_tol, a.expert_grasp_band)
        except ValueError as e:
            p.error(str(e))
    if a.eval_only and not (a.out / "probe.pt").is_file():
        p.error(f"--eval-only needs {a.out / 'probe.pt'} from an earlier run")
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    points = not a.no_points
    a.out.mkdir(parents=True, exist_ok=True)

    if a.collect:
        tag = ("" if points else "_nopoints") + ("" if a.expert == "oracle" else f"_{a.expert}")
        kw = dict(xy_tol=a.expert_xy_tol, grasp_band=a.expert_grasp_band) if loose else {}
        tag += "".join(f"_{k}{v:g}" for k, v in kw.items() if v is not None) + (f"_dart{a.dart:g}" if a.dart else "")
        cache = a.out.parent / f"demos_{a.collect}{tag}.npz"
        x, y, lengths = collect(a.collect, cache, points, a.expert, a.dart, **kw)
        n_demos = int(np.load(cache)["demonstrations"])
    else:
        x, y, lengths = load(a.data, points)
        n_demos = len(list(a.data.glob("ep_*.h5")))
    x = with_context(x, y, lengths, a.history, a.stride, a.prev_action)
    stats = Stats.of(x, y)
    net = make_net(x.shape[1], y.shape[1])
    loss = torch.tensor(float("nan"))
    train_s = 0.0
    if a.eval_only:
        saved = torch.load(a.out / "probe.pt")
        net.load_state_dict(saved["net"])
        if bool(saved.get("gripper_bce", False)) != a.gripper_bce:
            p.error(f"{a.out / 'probe.pt'} was trained with gripper_bce={saved.get('gripper_bce', False)}")
    else:
        grip_open = y[:, GRIP_COLS] > 0 if a.gripper_bce else None
        loss, train_s = fit(net, *stats.normalise(x, y), a.steps, grip_open=grip_open)
        torch.save(dict(net=net.state_dict(), gripper_bce=a.gripper_bce, **stats.__dict__), a.out / "probe.pt")

    from topovla_ms.splits import first_seed
    from topovla_ms.tasks import make_env

    env = make_env("rope_pulling", num_envs=1, obs_mode="none", sim_backend="physx_cpu")
    s0 = first_seed("evaluate", "val")
    policy = Policy(net, stats, points, a.execute, a.history, a.stride, a.prev_action, a.gripper_bce)
    rows = []
    for i in range(a.trials):
        rows.append(rollout(env, policy, s0 + i)[0])
        print(json.dumps(rows[-1]), flush=True)
    n_ok = sum(r["success"] for r in rows)
    summary = dict(
        inputs="state+goal+rope_points" if points else "state+goal",
        expert=a.expert if a.collect else "oracle (pipeline data)",
        demonstrations=n_demos,
        frames=len(x),
        steps=a.steps,
        execute=a.execute,
        history=a.history,
        stride=a.stride,
        prev_action=a.prev_action,
        gripper_bce=a.gripper_bce,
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
