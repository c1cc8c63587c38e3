"""Contract test over every registered task (ManiSkill's tests/test_envs.py runs one check over every env id):
its TaskSpec is consistent with its env class and oracle, the stage modules branch on no task name, and
(sim) the env built by the one factory answers every planning hook Algorithm 1 calls."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest
import torch

import topovla_ms.tasks as tasks
from topovla_ms.tasks import TASKS, TaskSpec, task_spec

ROOT = Path(__file__).resolve().parents[1]
STAGE_MODULES = ("augment.py", "evaluate.py", "vlm_eval.py", "gallery.py", "collect.py")


@pytest.mark.parametrize("name", sorted(TASKS))
def test_spec_matches_its_env_and_oracle(name):
    from mani_skill.utils.registration import REGISTERED_ENVS

    from topovla_ms.planning.oracle import ORACLES, ScriptedOracle

    spec = task_spec(name)
    assert isinstance(spec, TaskSpec) and spec.name == name and spec.env_id == TASKS[name]
    with pytest.raises(AttributeError):  # frozen
        spec.active_arm = 0  # type: ignore[misc]
    cls = REGISTERED_ENVS[spec.env_id].cls
    assert cls.task_name == name
    # "can starts be mismatched?" has one answer: the spec, and it agrees with what the env accepts
    assert spec.mismatched_starts == ("mismatch_prob" in inspect.signature(cls.__init__).parameters)
    assert spec.env_kwargs(0.3) == ({"mismatch_prob": 0.3} if spec.mismatched_starts else {})
    assert spec.env_kwargs(None) == {}
    assert ORACLES[name] is spec.oracle and issubclass(spec.oracle, ScriptedOracle)
    assert spec.active_arm in (0, 1) and spec.perturb_std > 0
    assert all(isinstance(a, str) and a for a in spec.touch_ok)
    for hook, arity in (("planning_world", 2), ("correction_candidates", 4), ("correction_orientation", 2)):
        assert len(inspect.signature(getattr(spec, hook)).parameters) == arity, hook


def test_unknown_task_and_bad_spec_are_errors():
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        task_spec("nope")
    with pytest.raises(ValueError, match="active_arm"):
        TaskSpec(name="x", env_id="X-v1", oracle=object, planning_world=lambda e, a: None, active_arm=2)
    with pytest.raises(ValueError, match="perturb_std"):
        TaskSpec(name="x", env_id="X-v1", oracle=object, planning_world=lambda e, a: None, perturb_std=0.0)


def test_no_task_names_in_the_stage_modules():
    """Knowledge of a task lives in its spec: no stage compares a task name or knows an env id."""
    names = "|".join(sorted(TASKS))
    compare = re.compile(rf"""(==|!=|\bin)\s*\(?\s*["']({names})["']|["']({names})["']\s*(==|!=)""")
    env_ids = re.compile("|".join(re.escape(e) for e in TASKS.values()))
    for mod in STAGE_MODULES:
        src = (ROOT / "topovla_ms" / mod).read_text()
        assert not compare.search(src), f"{mod}: {compare.search(src).group(0)}"
        assert not env_ids.search(src), f"{mod}: {env_ids.search(src).group(0)}"
        assert "TASK_DEFAULTS" not in src and 'mismatch_prob" in inspect' not in src
    # the gallery draws whatever tasks its data holds: it names none, not even in text
    src = (ROOT / "topovla_ms" / "gallery.py").read_text().lower()
    for name in TASKS:
        for spelling in (name, name.replace("_", " "), name.replace("_", "")):
            assert spelling not in src, f"gallery.py names the task {spelling!r}"


class _FakeBoxEnv:
    """Just what Box Pickup's correction_candidates reads (no SAPIEN)."""

    task_name = "box_pickup"

    def __init__(self):
        self.unwrapped = self
        self.gate_x = torch.tensor([0.45])
        self.rack_half_width = torch.tensor([0.12])
        self.rack_height = torch.tensor([0.35])

    def ee_poses(self):
        p = torch.zeros(1, 2, 7)
        p[0, :, 3] = 1.0
        p[0, 1, :3] = torch.tensor([0.5, 0.0, 0.2])
        return p


def test_candidate_targets_use_the_task_hook_and_are_seed_deterministic():
    from topovla_ms.augment import AugmentConfig, candidate_orientation, candidate_targets

    env, arm = _FakeBoxEnv(), 1
    cfg = AugmentConfig(task="box_pickup", num_candidates=6)
    a = candidate_targets(env, arm, cfg, torch.Generator().manual_seed(0))
    b = candidate_targets(env, arm, cfg, torch.Generator().manual_seed(0))
    assert a.shape == (6, 3) and torch.equal(a, b)
    hint = a[3:]  # the task-informed half: in front of the gate, outside the right post, below the rack top
    assert (hint[:, 0] <= 0.45 - 0.06 + 1e-6).all() and (hint[:, 0] >= 0.45 - 0.12 - 1e-6).all()
    assert (hint[:, 1] <= -(0.12 + 0.07) + 1e-6).all() and (hint[:, 1] >= -(0.12 + 0.12) - 1e-6).all()
    assert (hint[:, 2] >= 0.12 - 1e-6).all() and (hint[:, 2] <= 0.3 + 1e-6).all()
    assert candidate_orientation(env, arm) is None
    assert AugmentConfig(task="box_pickup").task_default("perturb_std") == task_spec("box_pickup").perturb_std
    assert AugmentConfig(task="box_pickup", perturb_std=0.2).task_default("perturb_std") == 0.2


@pytest.mark.sim
@pytest.mark.parametrize("name", sorted(TASKS))
def test_env_from_the_one_factory_answers_every_planning_hook(name):
    from topovla_ms.planning.collision import CollisionWorld
    from topovla_ms.planning.kinematics import PandaKinematics

    spec = task_spec(name)
    env = tasks.make_env(
        name, num_envs=1, obs_mode="none", sim_backend="physx_cpu", image_size=(32, 32), mismatch_prob=0.5
    )
    try:
        assert env.action_space.shape == (14,)  # flat [left(7), right(7)]
        if spec.mismatched_starts:
            assert env.unwrapped.mismatch_prob == 0.5
        env.reset(seed=3)
        world, kin = spec.planning_world(env, spec.active_arm)
        assert isinstance(world, CollisionWorld) and isinstance(kin, PandaKinematics)
        c = spec.correction_candidates(env, spec.active_arm, 3, torch.Generator().manual_seed(0))
        assert c.ndim == 2 and c.shape[1] == 3 and c.shape[0] <= 3 and torch.isfinite(c).all()
        q = spec.correction_orientation(env, spec.active_arm)
        assert q is None or (q.shape == (4,) and abs(float(q.norm()) - 1) < 1e-4)
        u = env.unwrapped
        state, elapsed = u.snapshot_state()
        ee0 = u.ee_poses().clone()
        oracle = spec.oracle()
        oracle.reset(env)
        _, _, _, _, info = env.step(oracle.act(env))
        assert "hv" in info and int(u.elapsed_steps[0]) == int(elapsed[0]) + 1
        assert isinstance(u.arm_contacts(spec.active_arm, spec.touch_ok), list)
        back = u.restore_state(state, elapsed)  # snapshot/restore are env methods: the same state again
        assert int(u.elapsed_steps[0]) == int(elapsed[0]) and "hv" in back
        assert torch.allclose(u.ee_poses(), ee0, atol=1e-5)
    finally:
        env.close()


@pytest.fixture
def fourth_task(monkeypatch):
    """Register tests/_fourth_task.py's task by its one registry line (undone after the test)."""
    import _fourth_task as mod

    monkeypatch.setitem(tasks._REGISTRY, mod.NAME, (mod.ENV_ID, "_fourth_task"))
    monkeypatch.setitem(tasks.TASKS, mod.NAME, mod.ENV_ID)
    return mod


@pytest.mark.sim
def test_a_fourth_task_runs_collect_planning_hooks_and_an_evaluation_trial(fourth_task, tmp_path):
    """Adding a task: two files (here one test module) and a registry line; the stages run it unchanged."""
    from topovla_ms import augment as A
    from topovla_ms.collect import CollectConfig, collect
    from topovla_ms.data.format import read_episode
    from topovla_ms.evaluate import EvalConfig, MethodSpec, evaluate
    from topovla_ms.planning.collision import CollisionWorld

    name = fourth_task.NAME
    spec = task_spec(name)
    assert spec is fourth_task.SPEC and spec.active_arm == 0
    s = collect(
        CollectConfig(
            task=name,
            out=str(tmp_path / "d"),
            episodes=1,
            image_size=(32, 32),
            max_steps=5,
            keep_failed=True,
            progress=False,
        )
    )
    ep = read_episode(tmp_path / "d" / "ep_000000.h5")
    assert s.attempted == 1 and ep.env_id == fourth_task.ENV_ID and ep.actions.shape == (5, 14)

    cfg = A.AugmentConfig(task=name, image_size=(32, 32), num_candidates=4, mismatch_prob=1.0, progress=False)
    env = A.make_env(cfg)
    try:
        assert env.unwrapped.mismatch_prob == 1.0 and cfg.task_default("active_arm") == 0
        env.reset(seed=1)
        world, _ = A.planning_world(env, 0)
        t = A.candidate_targets(env, 0, cfg, torch.Generator().manual_seed(0))
        assert isinstance(world, CollisionWorld) and t.shape == (4, 3)
        assert (t[2:, 1] > 0).all()  # the task-informed half lies on the active (left, +y) arm's side
        assert A.candidate_orientation(env, 0) is None
    finally:
        env.close()

    res = evaluate(
        EvalConfig(task=name, trials=1, seed=7, max_steps=5, image_size=32, videos=0),
        [MethodSpec("oracle")],
        tmp_path / "eval",
        progress=False,
    )
    from topovla_ms.report import load_trials

    (trial,) = load_trials(res["json"])
    assert trial.task == name and trial.method == "oracle" and trial.seed == 7
