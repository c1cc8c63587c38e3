"""Does a trial depend on the episodes its env ran before? (docs/evaluation.md, "Parallelism and reproducibility")

    python benchmarks/trial_history_check.py --task rope_pulling --seeds 2000008 2000010 2000015 \
        --between 2000020 2000022 2000001 [--reconfiguration-freq 0] [--enhanced-determinism] [--reset-drive-targets]

Runs the scripted oracle (no learned model, no images) on `--seeds` in one env, then on `--between`, then on
`--seeds` again in reverse order (so each follows another episode than the first time) with a freshly
built oracle over the same env, and prints each seed's episode length both
times. Equal lengths: the env's reset fully determines a trial. The envs build a fresh PhysX scene at every
reset of a single env (`reconfiguration_freq` 1, tasks/scene.py); `--reconfiguration-freq 0` keeps one
scene across resets, as before that fix, and shows the dependence. `--enhanced-determinism` turns on PhysX's
flag of that name (`PhysxSceneConfig.enable_enhanced_determinism`) in the env's scene config;
`--reset-drive-targets` sets the arms' joint drive targets to their qpos at the end of every episode
initialisation (the first suspect; neither of the two changes the lengths).
"""

from __future__ import annotations

import argparse

import torch

from topovla_ms import evaluate as E


def _reset_drive_targets_after_init() -> None:
    """Patch the shared episode initialisation: drive targets = placed qpos (CPU sim) for both arms."""
    from topovla_ms.tasks.scene import TopoBimanualEnv

    init = TopoBimanualEnv._initialize_episode

    def patched(self, env_idx, options):
        init(self, env_idx, options)
        for agent in self.agent.agents:
            agent.robot.set_joint_drive_targets(agent.robot.get_qpos(), joints=agent.robot.active_joints)

    TopoBimanualEnv._initialize_episode = patched


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="rope_pulling")
    p.add_argument("--seeds", type=int, nargs="+", default=[2000008, 2000010, 2000015])
    p.add_argument("--between", type=int, nargs="+", default=[2000020, 2000022, 2000001])
    p.add_argument("--enhanced-determinism", action="store_true")
    p.add_argument("--reconfiguration-freq", type=int, default=None, help="ManiSkill's (1: a fresh scene every reset)")
    p.add_argument("--reset-drive-targets", action="store_true")
    a = p.parse_args()
    if a.reset_drive_targets:
        _reset_drive_targets_after_init()
    env_kwargs = (
        {"sim_config": {"scene_config": {"enable_enhanced_determinism": True}}} if a.enhanced_determinism else {}
    )
    if a.reconfiguration_freq is not None:
        env_kwargs["reconfiguration_freq"] = a.reconfiguration_freq
    first = min(a.seeds + a.between)
    cfg = E.EvalConfig(task=a.task, split="test", seed=first, trials=1, videos=0, workers=1, env_kwargs=env_kwargs)
    torch.set_num_threads(cfg.torch_threads)
    runner = E._Runner(cfg)
    oracle = E.MethodSpec("oracle")

    def length(seed: int) -> int:
        return int(runner.run(oracle, [seed], [], None)[0]["length"])

    before = {s: length(s) for s in a.seeds}
    for s in a.between:
        length(s)
    runner.methods.clear()  # a new oracle object: what is left is the env's own state
    after = {s: length(s) for s in reversed(a.seeds)}  # reversed: each seed follows another episode
    print(f"| task | enhanced determinism | seed | length, first | length, after {len(a.between)} more episodes |")
    print("| --- | --- | --- | --- | --- |")
    for s in a.seeds:
        flag = "on" if a.enhanced_determinism else "off"
        print(f"| {a.task} | {flag} | {s} | {before[s]} | {after[s]}{'' if after[s] == before[s] else ' (differs)'} |")
    # what outlives reset(): the robots' joint drive targets, read right after resetting to the first seed
    # following two different episodes (the simulator state itself is compared too)
    targets = []
    for prev in a.between[:2]:
        length(prev)
        u = runner.env.unwrapped
        runner.env.reset(seed=a.seeds[0])
        agents = getattr(u.agent, "agents", [u.agent])
        snap = {"state": u.get_state().clone()}
        for i, ag in enumerate(agents):  # the index: both arms may share a uid
            for j in ag.robot.get_active_joints():
                snap[f"arm {i} ({ag.uid})/{j.name}"] = j.drive_target.clone()
        targets.append(snap)
    x, y = targets
    print(f"\nAfter reset(seed={a.seeds[0]}) following seed {a.between[0]} vs seed {a.between[1]}:")
    print("| what | max abs difference |")
    print("| --- | --- |")
    for k in x:
        print(f"| {k} | {float((x[k].float() - y[k].float()).abs().max()):.4g} |")
    runner.close()


if __name__ == "__main__":
    main()
