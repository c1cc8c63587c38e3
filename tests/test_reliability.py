"""Crashes and bad inputs (issue 15): no command loses data, every bad input gets one clear line.

Each test here failed before its fix. The kill -9 tests kill a real process at a controlled point (a
patched function that sends SIGKILL to its own process) and compare the resumed output with an
uninterrupted run's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from topovla_ms.cli import main
from topovla_ms.data.format import Dataset, DatasetWriter
from topovla_ms.data.synthetic import synthetic_episode

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _log_to_this_tests_stderr():
    """Loggers created during an earlier test (mani_skill's) keep that test's closed capture stream; point
    them at this test's stderr, so a warning is a warning and not a 'Logging error' traceback."""
    import logging

    loggers = [logging.getLogger()] + [
        x for x in logging.root.manager.loggerDict.values() if isinstance(x, logging.Logger)
    ]
    for logger in loggers:
        for h in logger.handlers:
            if type(h) is logging.StreamHandler and h.stream not in (sys.stderr, sys.stdout):
                h.stream = sys.stderr  # (setStream would flush the closed one)
    yield


def _dataset(root: Path, n: int = 3, T: int = 6, image_size=(48, 48)) -> Path:
    w = DatasetWriter(root, {"synthetic": True})
    for i in range(n):
        w.add(synthetic_episode(T, seed=i, image_size=image_size), index=i)
    return root


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _episodes_equal(a: Path, b: Path) -> None:
    """Same manifest (but the timings) and the same arrays in every stored episode."""
    da, db = Dataset(a), Dataset(b)
    strip = lambda rs: [{k: v for k, v in vars(r).items() if k != "seconds"} for r in rs]
    assert strip(da.records) == strip(db.records)
    for ra, rb in zip(da.stored(success_only=False), db.stored(success_only=False)):
        ea, eb = da.read(ra), db.read(rb)
        for name in (
            "actions",
            "rgb",
            "state",
            "hv",
            "hv_value",
            "ee_pose",
            "subgoal",
            "success",
            "terminated",
            "waypoints",
            "prompt_kind",
        ):
            np.testing.assert_array_equal(getattr(ea, name), getattr(eb, name), err_msg=name)


def _cli(capsys, *argv) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    return rc, err


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------------------ 1. export --overwrite
@pytest.mark.parametrize("fmt", ["llamafactory", "lerobot"])
def test_export_overwrite_never_deletes_the_input(tmp_path, capsys, fmt):
    data = _dataset(tmp_path / "P" / "nominal", n=2)
    before = _tree(tmp_path / "P")
    for out in (data, tmp_path / "P", data / "sub"):  # --out is, contains, lies inside --data
        rc, err = _cli(capsys, "export", "--format", fmt, "--data", data, "--out", out, "--overwrite")
        assert rc == 2 and "--data" in _one_line(err) and str(out) in err
        assert _tree(tmp_path / "P") == before
    # an input that does not exist is found before the old output is touched
    old = tmp_path / "OLD"
    old.mkdir()
    (old / "keep.txt").write_text("precious")
    rc, err = _cli(capsys, "export", "--format", fmt, "--data", tmp_path / "nonexistent", "--out", old, "--overwrite")
    assert rc == 2 and "nonexistent" in _one_line(err)
    assert (old / "keep.txt").read_text() == "precious"


def test_export_failure_leaves_the_old_output_and_overwrite_swaps_at_the_end(tmp_path, monkeypatch):
    from topovla_ms.data import export_llamafactory as X

    data = _dataset(tmp_path / "d", n=2)
    out = tmp_path / "out"
    X.export_llamafactory(data, out, X.LlamaFactoryExportConfig(name="a"))
    first = _tree(out)

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(X, "_sharegpt", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        X.export_llamafactory(data, out, X.LlamaFactoryExportConfig(name="b", overwrite=True))
    assert _tree(out) == first  # the failed export changed nothing
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left behind
    monkeypatch.undo()
    X.export_llamafactory(data, out, X.LlamaFactoryExportConfig(name="b", overwrite=True))
    assert (out / "b_hv.json").is_file() and not (out / "a_hv.json").exists()


# ------------------------------------------------------------------------------ 3. train over a run
# settings both tiny training runs share: a small encoder, tiny batches, no plots or progress bars, 1 thread
_TINY_COMMON = (
    "model.image_size=48",
    "model.stem_stride=4",
    "model.encoder_channels=[8, 16, 16]",
    "model.dim=16",
    "model.heads=2",
    "train.batch_size=4",
    "train.warmup_steps=1",
    "train.plot=false",
    "train.progress=false",
    "train.num_threads=1",
)


def _run_args(data: Path, out: Path, steps: int, settings: tuple[str, ...]) -> list[str]:
    args = ["--data", str(data), "--output", str(out), "--steps", str(steps)]
    for kv in (*_TINY_COMMON, *settings):
        args += ["--set", kv]
    return args


def _tiny_run(tmp_path: Path, data: Path, out: Path, steps: int = 6) -> list[str]:
    return _run_args(
        data,
        out,
        steps,
        (
            "model.context_depth=1",
            "model.expert_depth=1",
            "train.save_every=3",
            "train.log_every=1",
            "data.stats_batches=1",
        ),
    )


def _tiny_vlm_run(data: Path, out: Path, steps: int = 2) -> list[str]:
    return _run_args(
        data, out, steps, ("model.depth=1", "model.waypoint_depth=1", "train.save_every=0", "train.eval_every=0")
    )


@pytest.mark.usefixtures("one_thread")
@pytest.mark.parametrize("command", ["train-vla", "train-vlm"])
def test_training_refuses_to_overwrite_an_existing_run(tmp_path, capsys, command):
    data = _dataset(tmp_path / "d", n=2)
    out = tmp_path / "run"
    args = _tiny_run(tmp_path, data, out, steps=2) if command == "train-vla" else _tiny_vlm_run(data, out)
    assert main([command, *args]) == 0
    capsys.readouterr()
    before = _tree(out)
    rc, err = _cli(capsys, command, *args)
    line = _one_line(err)
    assert rc == 2 and str(out) in line and "--resume" in line and "--overwrite" in line
    assert _tree(out) == before  # nothing of the run was touched
    assert main([command, *args, "--overwrite"]) == 0
    capsys.readouterr()
    assert (out / "checkpoints" / "latest").is_file()


# ------------------------------------------------------------------------------ 4. config holes
@pytest.mark.parametrize(
    "yaml_text, sets, expect",
    [
        ("trian:\n  steps: 3\n", [], "unknown top-level section(s) ['trian']"),
        ("", [], "the config file is empty"),
        ("train:\n  steps: ten\n", [], "train.steps: expected an int, got 'ten'"),
        ("train: {}\n", ["train.steps=abc"], "train.steps: expected an int, got 'abc'"),
        ("model:\n  dim: big\n", [], "model.dim: expected an int, got 'big'"),
        ("model:\n  dimm: 3\n", [], "model: unknown key(s) ['dimm']"),
        ("train: [1, 2]\n", [], "train: expected a mapping"),
    ],
)
@pytest.mark.parametrize("command", ["train-vla", "train-vlm"])
def test_run_config_errors_name_the_key_and_type(tmp_path, capsys, command, yaml_text, sets, expect):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml_text)
    argv = [command, "--config", cfg, "--data", tmp_path / "absent", "--output", tmp_path / "run"]
    for s in sets:
        argv += ["--set", s]
    rc, err = _cli(capsys, *argv)
    assert rc == 2 and expect in _one_line(err)
    assert not (tmp_path / "run").exists()


def test_empty_collect_config_is_an_error(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text("# nothing here\n")
    rc, err = _cli(capsys, "collect", "--config", tmp_path / "c.yaml", "--out", tmp_path / "d")
    assert rc == 2 and "empty" in _one_line(err) and not (tmp_path / "d").exists()


def test_pipeline_checks_every_section_before_running_anything(tmp_path, capsys):
    import yaml

    tiny = yaml.safe_load((REPO / "configs" / "tiny.yaml").read_text())
    cases = [
        (lambda c: c["evaluate"].update(trails=3), "'evaluate'", "trails"),
        (lambda c: c["train_vla"]["train"].update(steps="ten"), "'train_vla'", "train.steps: expected an int"),
        (lambda c: c["train_vlm"]["model"].update(dim="big"), "'train_vlm'", "model.dim: expected an int"),
        (lambda c: c["augment"].update(max_stepz=3), "'augment'", "max_stepz"),
        (lambda c: c["evaluate"].update(methods=["base", "ourz"]), "'evaluate'", "ourz"),
        (lambda c: c["collect"].update(episodes="many"), "'collect'", "episodes: expected an int"),
    ]
    for edit, section, expect in cases:
        cfg = json.loads(json.dumps(tiny))
        edit(cfg)
        path = tmp_path / "p.yaml"
        path.write_text(yaml.safe_dump(cfg))
        rc, err = _cli(capsys, "pipeline", "--config", path, "--out", tmp_path / "out")
        line = _one_line(err)
        assert rc == 2 and section in line and expect in line, line
        assert not (tmp_path / "out").exists()  # nothing ran, nothing was written
    (tmp_path / "empty.yaml").write_text("")
    rc, err = _cli(capsys, "pipeline", "--config", tmp_path / "empty.yaml", "--out", tmp_path / "out")
    assert rc == 2 and "empty" in _one_line(err)
    (tmp_path / "nostage.yaml").write_text("task: box_pickup\n")
    rc, err = _cli(capsys, "pipeline", "--config", tmp_path / "nostage.yaml", "--out", tmp_path / "out")
    assert rc == 2 and "no stage" in _one_line(err)
    rc, err = _cli(
        capsys, "pipeline", "--config", REPO / "configs" / "tiny.yaml", "--out", tmp_path / "out", "--jobs", "0"
    )
    assert rc == 2 and "jobs" in _one_line(err) and not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------ 5. OS errors
def test_os_errors_are_one_line_naming_the_path(tmp_path, capsys, monkeypatch):
    afile = tmp_path / "afile"
    afile.write_text("x")
    data = _dataset(tmp_path / "d", n=1)
    for out in (afile, afile / "sub"):  # an output that is a file, an output under a file
        rc, err = _cli(capsys, "collect", "--episodes", "1", "--out", out, "--no-progress")
        assert rc in (1, 2) and str(afile) in _one_line(err)
        rc, err = _cli(capsys, "export", "--format", "llamafactory", "--data", data, "--out", out)
        assert rc in (1, 2) and str(afile) in _one_line(err)
        rc, err = _cli(capsys, "train-vla", "--data", data, "--output", out)
        assert rc in (1, 2) and str(afile) in _one_line(err)
    # a folder the user may not write in (simulated: the tests may run as root, who may write anywhere)
    import topovla_ms.collect as C

    def denied(cfg, **kw):
        raise PermissionError(13, "Permission denied", str(tmp_path / "ro" / "manifest.json"))

    monkeypatch.setattr(C, "collect", denied)
    rc, err = _cli(capsys, "collect", "--episodes", "1", "--out", tmp_path / "ro")
    assert (
        rc == 1 and _one_line(err) == f"topovla collect: error: {tmp_path / 'ro' / 'manifest.json'}: Permission denied"
    )


# ------------------------------------------------------------------------------ 6. resume checks files
def test_collect_resume_redoes_a_truncated_episode(tmp_path, capsys):
    from topovla_ms.collect import CollectConfig, collect
    from topovla_ms.data.synthetic import FakeOracle, FakeTaskEnv

    def run(out, **kw):
        return collect(
            CollectConfig(out=str(out), episodes=3, image_size=(24, 32), progress=False, **kw),
            env_factory=lambda c: FakeTaskEnv(),
            oracle_factory=lambda e: FakeOracle(),
        )

    run(tmp_path / "full")
    run(tmp_path / "part")
    h5 = tmp_path / "part" / "ep_000001.h5"
    h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])  # truncated behind the manifest's back
    s = run(tmp_path / "part", resume=True)
    assert s.attempted == 1 and s.rows[0]["index"] == 1 and s.total_successful == 2
    assert "episode 1 (ep_000001.h5) failed its resume check" in capsys.readouterr().err
    _episodes_equal(tmp_path / "full", tmp_path / "part")


def test_resume_skips_a_torn_last_metrics_line(tmp_path):
    import torch

    from topovla_ms.learners.train import TrainConfig, read_metrics, train

    class Lin(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Linear(2, 1)

        def forward(self, b):
            return {"loss": ((self.w(b["x"]) - b["y"]) ** 2).mean()}

        def save_pretrained(self, folder):
            from safetensors.torch import save_file

            save_file(self.state_dict(), str(Path(folder) / "model.safetensors"))
            (Path(folder) / "config.json").write_text("{}")

    g = torch.Generator().manual_seed(0)
    data = [{"x": torch.randn(4, 2, generator=g), "y": torch.randn(4, 1, generator=g)}]
    cfg = dict(
        output_dir=str(tmp_path / "run"), steps=4, save_every=2, log_every=1, warmup_steps=1, progress=False, plot=False
    )
    train(Lin(), data, TrainConfig(**{**cfg, "steps": 2}))
    metrics = tmp_path / "run" / "metrics.jsonl"
    with metrics.open("a") as f:
        f.write('{"step": 3, "loss": 0.12')  # a kill in mid-write
    res = train(Lin(), data, TrainConfig(**cfg), resume=True)
    assert res.step == 4
    assert [r["step"] for r in read_metrics(metrics)] == [1, 2, 3, 4]
    assert all(json.loads(line) for line in metrics.read_text().splitlines())


# ------------------------------------------------------------------------------ 2. augment resume
_AUGMENT_RUN = textwrap.dedent(
    """
    import os, signal, sys
    import torch
    from topovla_ms import augment as A
    from topovla_ms.data.synthetic import synthetic_episode

    class Env:
        def close(self):
            pass

    class Base:
        def __init__(self, cfg, env, gen):
            pass

    def fake_instance(env, cfg, base, i, writer, counts, gen):
        # two stored episodes per instance, drawn from the instance's generator like Algorithm 1's
        for k in range(2):
            counts.perturbations += 1
            counts.corrections += 1
            T = 3 + int(torch.randint(0, 4, (1,), generator=gen))
            ep = synthetic_episode(T, seed=cfg.seed + i, source="correction", image_size=(16, 16))
            A._add(writer, ep, dict(instance=i, seed=cfg.seed + i, step=k, hv_start=1))
            if os.environ.get("KILL_AT") == f"{i}:{k}":
                os.kill(os.getpid(), signal.SIGKILL)  # kill -9 between an instance's two episodes

    A._run_instance = fake_instance
    A.BasePolicy = Base
    cfg = A.AugmentConfig(task="box_pickup", out=sys.argv[1], episodes=3, progress=False,
                          resume=len(sys.argv) > 2)
    print(A.run_augment(cfg, env_factory=lambda c: Env()))
    """
)


def _augment(script: Path, out: Path, *, resume: bool = False, kill_at: str | None = None):
    env = {**os.environ, "KILL_AT": kill_at or "", "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(script), str(out), *(["resume"] if resume else [])],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_augment_resume_after_kill_in_mid_instance_matches_uninterrupted_run(tmp_path):
    script = tmp_path / "aug.py"
    script.write_text(_AUGMENT_RUN)
    full = _augment(script, tmp_path / "full")
    assert full.returncode == 0, full.stderr[-2000:]
    killed = _augment(script, tmp_path / "part", kill_at="1:0")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert len(Dataset(tmp_path / "part").records) == 3  # instance 0's two, instance 1's first
    resumed = _augment(script, tmp_path / "part", resume=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert resumed.stdout == full.stdout  # the same counts: 3 instances, 6 corrections
    assert "'instances': 3" in full.stdout and "'corrections': 6" in full.stdout
    _episodes_equal(tmp_path / "full", tmp_path / "part")
    assert len(Dataset(tmp_path / "part").records) == 6


# ------------------------------------------------------------------------------ 7. parse_peek bounded
def test_parse_peek_is_linear_on_unterminated_tags():
    from topovla_ms.peek import parse_peek

    text = "TRAJECTORY: " + "<ans>" * 19000 + " MASK: <ans>[(0.1, 0.2)]</ans>"  # 95k characters
    t0 = time.perf_counter()
    prompt, reason = parse_peek(text)
    assert time.perf_counter() - t0 < 0.5  # was 10 s: a lazy regex retried from every <ans>
    assert reason == "TRAJECTORY: has no <ans>...</ans>" and not prompt.paths
    ok, reason = parse_peek("TRAJECTORY: <ans>[(0.5, 0.25)]</ans> <ans>x</ans> MASK: <ans>[(0.1, 0.2)]</ans>")
    assert reason is None and ok.paths[0].tolist() == [[0.5, 0.25]]


# ------------------------------------------------------------------------------ 8. empty batches
@pytest.mark.parametrize("backend", ["auto", "eager", "compiled"])
def test_hv_signature_of_an_empty_batch_is_empty(backend):
    import torch

    from topovla_ms import linking_jit
    from topovla_ms.topology import hv_signature, linking_number, min_segment_distance

    obstacle = torch.tensor([[0.0, -1, -1], [0, 1, -1], [0, 1, 1], [0, -1, 1]], dtype=torch.float64)
    for loops in (torch.zeros(0, 8, 3, dtype=torch.float64), torch.zeros(0, 8, 3), torch.zeros(2, 0, 8, 3)):
        r = hv_signature(loops, obstacle.to(loops.dtype), backend=backend)
        shape = loops.shape[:-2]
        assert r.hv.shape == r.value.shape == r.valid.shape == r.min_distance.shape == shape
        assert r.hv.dtype == torch.long and r.valid.dtype == torch.bool
        assert linking_number(loops, obstacle.to(loops.dtype), backend=backend).shape == shape
        assert min_segment_distance(loops, obstacle.to(loops.dtype)).shape == shape
    if linking_jit.available():  # the Numba kernel itself: no read past an empty side
        lk, d2 = linking_jit.small_pairs(np.zeros((0, 8, 3)), obstacle.numpy()[None])
        assert lk.shape == d2.shape == (0,)


# ------------------------------------------------------------------------------ fullwidth digits
def test_parsers_read_ascii_digits_only():
    from topovla_ms.peek import parse_peek
    from topovla_ms.prompts import parse_hv, parse_waypoints

    w, reason = parse_waypoints("<wp>(１２,３４)</wp>")
    assert w.shape == (0, 2) and reason is not None
    assert parse_hv("<hv>１</hv>")[0] is None and parse_hv("<hv>1</hv>")[0] == 1
    p, reason = parse_peek("TRAJECTORY: <ans>[(０.1, 0.2)]</ans> MASK: <ans>[]</ans>")
    assert not p.paths and reason is not None
    assert parse_waypoints("<wp>(12,34)</wp>")[1] is None


# ------------------------------------------------------------------------------ kill -9 in training
_TRAIN_RUN = textwrap.dedent(
    """
    import json, os, signal, sys
    import topovla_ms.learners.train as T
    from topovla_ms.cli import main

    real = T.save_checkpoint
    def dying_save(path, *a, **k):
        out = real(path, *a, **k)
        if os.environ.get("KILL_AFTER_CHECKPOINT") == path.name:
            with open(path.parent.parent / "metrics.jsonl", "a") as f:
                f.write('{"step": 4, "loss": 0.1')  # a torn last line, as a kill in mid-write leaves it
            os.kill(os.getpid(), signal.SIGKILL)
        return out
    T.save_checkpoint = dying_save
    sys.exit(main(json.loads(sys.argv[1])))
    """
)


@pytest.mark.slow
def test_train_vla_resume_after_kill_matches_uninterrupted_run(tmp_path):
    from safetensors.numpy import load_file

    from topovla_ms.learners.train import read_metrics

    data = _dataset(tmp_path / "d", n=2)
    script = tmp_path / "train.py"
    script.write_text(_TRAIN_RUN)

    def run(out, *extra, kill=""):
        argv = ["train-vla", *_tiny_run(tmp_path, data, out, steps=6), *extra]
        env = {**os.environ, "KILL_AFTER_CHECKPOINT": kill, "OMP_NUM_THREADS": "1"}
        return subprocess.run(
            [sys.executable, str(script), json.dumps(argv)],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )

    full = run(tmp_path / "full")
    assert full.returncode == 0, full.stderr[-2000:]
    killed = run(tmp_path / "part", kill="step_0000003")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    refused = run(tmp_path / "part")  # a fresh run over the killed one is refused ...
    assert refused.returncode == 2 and "--resume" in refused.stderr
    resumed = run(tmp_path / "part", "--resume")  # ... and --resume continues it past the torn line
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    ckpt = lambda run: load_file(str(tmp_path / run / "checkpoints" / "step_0000006" / "model.safetensors"))
    a, b = ckpt("full"), ckpt("part")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    rows = lambda run: [
        {k: v for k, v in r.items() if k not in ("samples_per_s", "elapsed_s")}
        for r in read_metrics(tmp_path / run / "metrics.jsonl")
    ]
    assert rows("full") == rows("part") and [r["step"] for r in rows("part")] == [1, 2, 3, 4, 5, 6]


# ------------------------------------------------------------------------------ smaller ones
def test_stage_summaries_point_at_the_final_folder_not_the_partial_one(tmp_path):
    from topovla_ms.stages import Stage, run_stages

    def fn(section, inputs, out):
        ckpt = out / "checkpoints" / "step_0000001"
        ckpt.mkdir(parents=True)
        (ckpt / "train_config.json").write_text(json.dumps({"train": {"output_dir": str(out)}}))
        (out / "trials.csv").write_text(f"method,video\nbase,{out / 'videos' / 'a.mp4'}\n")
        (out / "results.json").write_text(json.dumps({"video": str(out.resolve() / "videos" / "a.mp4")}))
        return {"checkpoint": str(ckpt)}

    [o] = run_stages([Stage("train", fn, {"x": 1})], tmp_path / "root", log=lambda m: None)
    final = tmp_path / "root" / "train"
    marker = json.loads((final / "_stage.json").read_text())
    assert marker["summary"]["checkpoint"] == str(final / "checkpoints" / "step_0000001") == o.summary["checkpoint"]
    cfg = json.loads((final / "checkpoints" / "step_0000001" / "train_config.json").read_text())
    assert cfg["train"]["output_dir"] == str(final)
    assert str(final / "videos" / "a.mp4") in (final / "trials.csv").read_text()
    assert json.loads((final / "results.json").read_text())["video"] == str(final.resolve() / "videos" / "a.mp4")
    assert ".partial" not in "".join(p.read_text() for p in final.rglob("*") if p.is_file())


def test_results_json_is_strict_json(tmp_path):
    from topovla_ms.report import TrialResult, load_trials, write_report

    trials = [TrialResult("base", "box_pickup", s, True, False, True, 10) for s in range(2)]  # no mismatched start
    paths = write_report(trials, tmp_path)

    def no_nan(name):
        raise ValueError(f"bare {name} in results.json")

    data = json.loads(paths["json"].read_text(), parse_constant=no_nan)
    assert data["summaries"][0]["correction_rate"] is None
    assert load_trials(paths["json"]) == trials


@pytest.mark.parametrize(
    "kwargs, expect",
    [
        ({"robot_init_qpos_noise": float("nan")}, "robot_init_qpos_noise"),
        ({"robot_init_qpos_noise": -0.1}, "robot_init_qpos_noise"),
        ({"num_envs": 0}, "num_envs must be an integer >= 1"),
        ({"sim_backend": "bogus"}, "unknown sim_backend 'bogus'"),
    ],
)
def test_env_settings_get_one_clear_error(kwargs, expect):
    import gymnasium as gym

    import topovla_ms.tasks  # noqa: F401 - registers the envs

    with pytest.raises(ValueError, match=expect.replace("(", r"\(")):
        gym.make("TopoBoxPickup-v1", obs_mode="none", **kwargs)


@pytest.mark.sim
def test_box_pickup_mismatch_option_must_be_bools():
    import gymnasium as gym

    import topovla_ms.tasks  # noqa: F401

    env = gym.make("TopoBoxPickup-v1", obs_mode="none", camera_width=32, camera_height=32)
    try:
        with pytest.raises(ValueError, match=r"options\['mismatch'\] must be a bool"):
            env.reset(seed=0, options={"mismatch": "yes"})
        _, info = env.reset(seed=0, options={"mismatch": True})
        assert bool(info["mismatched"].all())
    finally:
        env.close()


# ------------------------------------------------------------------------------ kill -9 in a real collection
_COLLECT_RUN = textwrap.dedent(
    """
    import os, signal, sys
    from topovla_ms.cli import main
    real = os.replace
    def dying_replace(src, dst):
        if os.environ.get("KILL_AT") and str(dst).endswith(os.environ["KILL_AT"]):
            os.kill(os.getpid(), signal.SIGKILL)  # kill -9 in the middle of writing that episode
        real(src, dst)
    os.replace = dying_replace
    sys.exit(main(["collect", "--config", "configs/collect/quickstart.yaml", "--out", sys.argv[1], "--episodes", "2",
                   "--image-size", "48", "48", "--max-steps", "4", "--keep-failed", "--no-progress",
                   *sys.argv[2:]]))
    """
)


@pytest.mark.sim
@pytest.mark.slow
def test_real_collect_killed_mid_write_resumes_to_the_uninterrupted_dataset(tmp_path):
    """The tiny preset's Box Pickup env and oracle, 4 steps per episode (stored although cut short): a
    kill -9 between episode 1's .h5 and .json renames, `--resume` in a new process, bitwise the same."""
    script = tmp_path / "collect.py"
    script.write_text(_COLLECT_RUN)

    def run(out, *extra, kill=""):
        env = {**os.environ, "KILL_AT": kill, "OMP_NUM_THREADS": "1"}
        return subprocess.run(
            [sys.executable, str(script), str(out), *extra],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )

    full = run(tmp_path / "full")
    assert full.returncode == 0, full.stderr[-2000:]
    killed = run(tmp_path / "part", kill="ep_000001.json")
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert [r.index for r in Dataset(tmp_path / "part").records] == [0]
    resumed = run(tmp_path / "part", "--resume")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "1 episodes run (1 already done)" in resumed.stdout
    _episodes_equal(tmp_path / "full", tmp_path / "part")
    assert len(Dataset(tmp_path / "part").records) == 2
