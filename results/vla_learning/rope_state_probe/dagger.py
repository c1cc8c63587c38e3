"""DAgger on the privileged-state Rope probe (issue 13): does data from the policy's own states lift
behaviour cloning of Rope Pulling past the ~1/3 that more demonstrations and a history did not?

The probe (`probe.py`: an MLP from robot state, goal and rope centreline to a 10-action chunk, 10 run per
chunk) is trained on oracle demonstrations, then each iteration rolls the current policy out on `--rollouts`
training-side starts (collect-block seeds from 5,000, disjoint from the demonstrations' 0-319) with the
scripted oracle *shadowing* it: at every visited state the oracle's action is recorded as the label, and
the oracle's own subgoal sequence advances from the states the policy reaches (no timeouts, so a label
keeps asking for a subgoal until the policy gets there; a rope grasped by the policy before the oracle's
grasp moves it on to its grasp, and a rope not held while lifting or pulling back to that cycle's
pre-grasp: `ShadowOracle`). The
aggregate (demonstrations + every iteration's labelled rollouts) is fitted again, warm-started, and the
policy evaluated on the same 30 validation nominal starts as the probe.

    python results/vla_learning/rope_state_probe/dagger.py --out DIR [--init DIR/probe.pt] [--iterations 3]
        [--shadow-tol DESCEND POS] [--demos-only]    # the control: the same refits, no rollouts
        [--expert reactive [--chunk-every K]]   # reactive.py's state-feedback expert demonstrates and labels
                                                # (cache demos_<N>_reactive); K: its own chunks as labels

Writes DIR/iterations.jsonl (one row per iteration), DIR/it<k>/{probe.pt, trials.jsonl}, DIR/dagger_<k>.npz
(each iteration's labelled rollouts); re-running resumes after the last finished iteration.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import probe  # noqa: E402
from reactive import HOLD_WIDTH, ReactiveRopeExpert  # noqa: E402

from topovla_ms.planning.rope_pulling_oracle import CYCLE, RopePullingOracle  # noqa: E402

HOLD_DIST = 0.03
"""Grasped link to TCP distance (m) within which the rope counts as held (~0.002 when the oracle holds it)."""
ROLLOUT_SEED = 5_000


class ShadowOracle(RopePullingOracle):
    """The Rope oracle as a DAgger expert: labels the states another policy visits.

    Its subgoal sequence advances from the states the policy reaches (no timeouts: a label keeps asking
    for a subgoal until the policy gets there) and follows the grasp state: the rope held by the active
    arm before the oracle's own grasp moves it to its grasp (close, then lift); the rope not held while
    lifting or pulling (a missed or dropped grasp) re-plans that cycle from its pre-grasp."""

    max_subgoal_steps = 10**9

    def act(self, env) -> torch.Tensor:
        self._check()
        u = env.unwrapped
        ar = torch.arange(u.num_envs, device=u.device)
        k = {n: i for i, n in enumerate(CYCLE)}
        step, cycle = self._index % len(CYCLE), self._index // len(CYCLE)
        q = u.robot_state()
        width = torch.stack([q[:, 7] + q[:, 8], q[:, 16] + q[:, 17]], 1)[ar, self.arm]
        ee = u.ee_poses()[ar, self.arm, :3]
        dist = torch.linalg.norm(u.rope.link_positions() - ee[:, None], dim=-1)  # [B, links]
        near, nearest = dist.min(-1)
        held = (width > HOLD_WIDTH[0]) & (width < HOLD_WIDTH[1]) & (near < HOLD_DIST)  # any link: a grasp is a grasp
        live = ~self.done & (self._planned == cycle)
        early = live & held & ((step == k["pre_grasp"]) | (step == k["descend"]))
        miss = live & ~held & ((step == k["lift"]) | (step == k["pull"]))
        if early.any():
            self.early += int(early.sum())
            self._index = torch.where(early, cycle * len(CYCLE) + k["grasp"], self._index)
            self.grasp_link = torch.where(early, nearest, self.grasp_link)
            self._steps = torch.where(early, torch.zeros_like(self._steps), self._steps)
        if miss.any():
            self.misses += int(miss.sum())
            # re-plan this cycle with the same arm: _plan switches arms at cycles > 0, so flip it first
            self.arm = torch.where(miss & (cycle > 0), 1 - self.arm, self.arm)
            self._index = torch.where(miss, cycle * len(CYCLE), self._index)
            self._steps = torch.where(miss, torch.zeros_like(self._steps), self._steps)
            self._planned = torch.where(miss, torch.full_like(self._planned, -1), self._planned)
        return super().act(env)

    def reset(self, env) -> None:
        super().reset(env)
        self.misses = 0
        self.early = 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--demos", type=int, default=160, help="oracle demonstrations (probe.py's cache in OUT/..)")
    p.add_argument("--init", type=Path, help="a probe.pt trained on those demonstrations (else trained here)")
    p.add_argument("--steps0", type=int, default=20_000, help="optimizer steps on the demonstrations")
    p.add_argument("--steps", type=int, default=8_000, help="optimizer steps per iteration (warm start)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate of the warm-started fits")
    p.add_argument("--shadow-tol", type=float, nargs=2, metavar=("DESCEND", "POS"),
                   help="the shadow oracle's descend / subgoal tolerances (m; the oracle: 0.005 / 0.012)")  # fmt: skip
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--rollouts", type=int, default=40, help="labelled policy rollouts per iteration")
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--execute", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--expert",
        choices=("shadow", "reactive"),
        default="shadow",
        help="the labeller (and, for reactive, the demonstrator): ShadowOracle or reactive.py's expert",
    )
    p.add_argument(
        "--chunk-every",
        type=int,
        default=0,
        help="label every k-th visited state with the expert's own 10-action chunk (sim state saved and restored; "
        "--expert reactive only) instead of the labels of the next 10 visited states",
    )
    p.add_argument("--demos-only", action="store_true",
                   help="control: the same warm-started fits on the demonstrations alone (no rollouts)")  # fmt: skip
    a = p.parse_args()
    if a.iterations < 1 or a.rollouts < 1 or a.trials < 1 or not 1 <= a.execute <= probe.CHUNK:
        p.error(f"--iterations, --rollouts, --trials >= 1 and 1 <= --execute <= {probe.CHUNK} required")
    if a.chunk_every < 0:
        p.error(f"--chunk-every must be >= 0, got {a.chunk_every}")
    if a.chunk_every and a.expert != "reactive":
        p.error("--chunk-every needs --expert reactive (the shadow oracle's subgoal counter would advance)")
    if a.init is not None and not a.init.is_file():
        p.error(f"--init {a.init}: no such file")
    if a.init is not None and torch.load(a.init).get("gripper_bce", False):
        p.error(f"--init {a.init} was trained with --gripper-bce, which DAgger's refits do not use")
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    tag = "" if a.expert == "shadow" else "_reactive"
    demonstrator = "oracle" if a.expert == "shadow" else "reactive"
    x0, y0, _ = probe.collect(a.demos, a.out.parent / f"demos_{a.demos}{tag}.npz", True, demonstrator)
    stats = probe.Stats.of(x0, y0)  # fixed by the demonstrations: warm starts stay on the same scale
    net = probe.make_net(x0.shape[1], y0.shape[1])
    log = a.out / "iterations.jsonl"
    done = [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []

    from topovla_ms.splits import first_seed
    from topovla_ms.tasks import make_env

    env = make_env("rope_pulling", num_envs=1, obs_mode="none", sim_backend="physx_cpu")
    s0 = first_seed("evaluate", "val")

    def evaluate(k: int, train_s: float, extra: dict) -> None:
        policy = probe.Policy(net, stats, True, a.execute)
        rows = [probe.rollout(env, policy, s0 + i)[0] for i in range(a.trials)]
        folder = a.out / f"it{k}"
        folder.mkdir(exist_ok=True)
        torch.save(dict(net=net.state_dict(), **stats.__dict__), folder / "probe.pt")
        (folder / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        n_ok = sum(r["success"] for r in rows)
        row = dict(iteration=k, split="val", trials=a.trials, successes=n_ok, train_s=round(train_s, 1), **extra)
        with log.open("a") as f:
            f.write(json.dumps(row) + "\n")
        done.append(row)
        print(json.dumps(row), flush=True)

    if done:  # resume: the last finished iteration's weights
        net.load_state_dict(torch.load(a.out / f"it{done[-1]['iteration']}" / "probe.pt")["net"])
    elif a.init is not None:
        net.load_state_dict(torch.load(a.init)["net"])
        evaluate(0, 0.0, dict(frames=len(x0), dagger_episodes=0, init=str(a.init)))
    else:
        _, train_s = probe.fit(net, *stats.normalise(x0, y0), a.steps0)
        evaluate(0, train_s, dict(frames=len(x0), dagger_episodes=0))

    for k in range(len(done), a.iterations + 1):
        # this iteration's labelled rollouts of the current policy (cached per iteration)
        cache = a.out / f"dagger_{k}.npz"
        if a.demos_only:
            _, train_s = probe.fit(net, *stats.normalise(x0, y0), a.steps, lr=a.lr)
            evaluate(k, train_s, dict(frames=len(x0), dagger_episodes=0, control="demos_only"))
            continue
        if not cache.is_file():
            policy = probe.Policy(net, stats, True, a.execute)
            expert = ShadowOracle() if a.expert == "shadow" else ReactiveRopeExpert()
            if a.shadow_tol:
                expert.descend_tol, expert.pos_tol = a.shadow_tol
            xs, ys, ok, misses, early = [], [], 0, 0, 0
            for i in range(a.rollouts):
                row, (fx, labels) = probe.rollout(
                    env, policy, ROLLOUT_SEED + (k - 1) * a.rollouts + i, expert, chunk_every=a.chunk_every
                )
                ok += row["success"]
                misses += expert.misses
                early += expert.early
                if fx is not None:
                    xs.append(fx)
                    ys.append(labels if a.chunk_every else probe.chunk_targets(labels))
                print(f"iteration {k} rollout {i}: success {row['success']} steps {row['steps']}", flush=True)
            np.savez(cache, x=np.concatenate(xs), y=np.concatenate(ys), successes=ok, misses=misses, early=early)
        parts = [np.load(a.out / f"dagger_{j}.npz") for j in range(1, k + 1)]
        x = torch.cat([x0, *(torch.from_numpy(z["x"]).float() for z in parts)])
        y = torch.cat([y0, *(torch.from_numpy(z["y"]).float() for z in parts)])
        _, train_s = probe.fit(net, *stats.normalise(x, y), a.steps, lr=a.lr)
        z = parts[-1]
        evaluate(k, train_s, dict(frames=len(x), dagger_episodes=k * a.rollouts,
                                  rollout_successes=int(z["successes"]), rollout_misses=int(z["misses"]),
                                  rollout_early_grasps=int(z["early"]), lr=a.lr, shadow_tol=a.shadow_tol,
                                  expert=a.expert, chunk_every=a.chunk_every))  # fmt: skip


if __name__ == "__main__":
    main()
