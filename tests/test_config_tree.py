"""One typed config tree (issue 16): every command takes `--config` YAML and `--set a.b=c`, the whole config
is checked against its dataclasses when it is loaded, and a bad key, a wrong type or a missing input folder
is one line naming it (exit 2), before anything is written."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from topovla_ms.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]


def _one_line(capsys, argv) -> tuple[int, str]:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return rc, lines[0]


def _yaml(tmp_path: Path, data: dict, name: str = "c.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _dataset(root: Path) -> Path:
    from topovla_ms.data.format import DatasetWriter
    from topovla_ms.data.synthetic import synthetic_episode

    w = DatasetWriter(root, {"synthetic": True})
    w.add(synthetic_episode(4, seed=0, image_size=(32, 32)), index=0)
    return root


def _out(command: str, tmp_path: Path) -> list:
    """`command`'s output flag (train-* say --output; hv-demo only prints)."""
    if command == "hv-demo":
        return []
    return ["--output" if command.startswith("train") else "--out", tmp_path / "out"]


# command -> (extra argv, a bad --config YAML, what the line must name)
BAD_CONFIGS = {
    "collect": ([], {"episodez": 3}, "episodez"),
    "augment": (["--policy", "oracle"], {"max_stepz": 3}, "max_stepz"),
    "evaluate": (["--method", "oracle"], {"trials": "ten"}, "trials: expected an int"),
    "train-vla": ([], {"train": {"steps": "ten"}}, "train.steps: expected an int"),
    "train-vlm": ([], {"data": {"balanse": "hv"}}, "data: unknown key(s) ['balanse']"),
    "eval-vlm": (["--vlm", "nowhere"], {"sets": {"oracle": {"modde": "subgoal"}}, "task": "box_pickup"}, "modde"),
    "export": (["--format", "llamafactory", "--data", "DATA"], {"everyy": 2}, "everyy"),
    "pipeline": ([], {"collect": {"episodes": 1}, "evaluate": {"methods": ["oracle"], "trails": 3}}, "trails"),
    "gallery": (["--data", "DATA"], {"scael": 3}, "unknown key(s) ['scael']"),
    "hv-demo": ([], {"points": "many"}, "points: expected an int"),
    "llamafactory-recipe": (
        ["--model", "m", "--data", "DATA"],
        {"recipe": {"lora_rankk": 16}},
        "recipe: unknown key(s) ['lora_rankk']",
    ),
}


@pytest.mark.parametrize("command", sorted(BAD_CONFIGS))
def test_a_bad_config_file_is_one_line_naming_the_key_and_the_file(tmp_path, capsys, command):
    extra, bad, expect = BAD_CONFIGS[command]
    data = _dataset(tmp_path / "data")
    extra = [str(data) if a == "DATA" else a for a in extra]
    cfg = _yaml(tmp_path, bad)
    rc, line = _one_line(capsys, [command, "--config", cfg, *extra, *_out(command, tmp_path)])
    assert rc == 2 and expect in line and str(cfg) in line, line
    assert not (tmp_path / "out").exists()


# command -> (extra argv, a bad --set, what the line must name)
BAD_SETS = {
    "collect": ([], "image_size=[48]", "image_size: expected 2 items"),
    "augment": (["--policy", "oracle"], "rrt.time_limit=2", "time_limit"),
    "evaluate": (["--method", "oracle"], "split=train", "unknown split 'train'"),
    "train-vla": ([], "model.dimm=3", "model: unknown key(s) ['dimm']"),
    "train-vlm": ([], "data.hv_frames={dirs: [x], share: 2}", "data.hv_frames: share must lie in (0, 1)"),
    "eval-vlm": (["--vlm", "nowhere", "--task", "box_pickup"], "batch_size=many", "batch_size: expected an int"),
    "export": (["--format", "lerobot", "--data", "DATA"], "crf=high", "crf: expected an int"),
    "pipeline": (["--config", REPO / "configs" / "tiny.yaml"], "evaluate.trials=many", "trials: expected an int"),
    "gallery": (["--data", "DATA"], "scale=x", "scale: expected an int, got 'x'"),
    "hv-demo": ([], "points=8", "points must be >= 16"),
    "llamafactory-recipe": (["--model", "m", "--data", "DATA"], "recipe.precision=fp8", "recipe: precision must be"),
}


@pytest.mark.parametrize("command", sorted(BAD_SETS))
def test_set_reaches_the_one_loader_on_every_command(tmp_path, capsys, command):
    extra, override, expect = BAD_SETS[command]
    data = _dataset(tmp_path / "data")
    extra = [str(data) if a == "DATA" else a for a in extra]
    if command.startswith("train"):
        extra = [*extra, "--data", data]
    rc, line = _one_line(capsys, [command, *extra, "--set", override, *_out(command, tmp_path)])
    assert rc == 2 and expect in line, line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "command, argv, key",
    [
        ("train-vla", [], "data.dirs[0]"),
        ("train-vlm", [], "data.dirs[0]"),
        ("eval-vlm", ["--vlm", "nowhere"], "data[0]"),
        ("gallery", [], "data[0]"),
    ],
)
def test_a_missing_data_folder_is_one_line_naming_the_key(tmp_path, capsys, command, argv, key):
    missing = tmp_path / "no_such_data"
    rc, line = _one_line(capsys, [command, *argv, "--data", missing, *_out(command, tmp_path)])
    assert rc == 2 and key in line and str(missing) in line and "does not exist" in line, line
    assert not (tmp_path / "out").exists()


def test_gallery_without_data_is_one_line_naming_it(tmp_path, capsys):
    """The gallery draws recorded datasets only: no `--data` (flag, `--set` or YAML) is a config error."""
    rc, line = _one_line(capsys, ["gallery", "--out", tmp_path / "out"])
    assert rc == 2 and "needs data (no default)" in line, line
    rc, line = _one_line(capsys, ["gallery", "--set", "data=[]", "--out", tmp_path / "out"])
    assert rc == 2 and "data: needs at least one dataset folder" in line, line
    assert not (tmp_path / "out").exists()


def test_set_values_land_in_each_commands_typed_config(tmp_path):
    """The positive side: `--set` changes the config each command builds (flags given on top still win)."""
    import argparse

    from topovla_ms import augment, collect, evaluate, vlm_eval
    from topovla_ms.data import export
    from topovla_ms.pipeline import resolve_config
    from topovla_ms.train_vla import apply_cli, check_run

    def parse(module, argv):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        return p.parse_args([str(a) for a in argv])

    c = collect.config_from_args(parse(collect, ["--set", "env_kwargs.mismatch_prob=0.25", "--episodes", "3"]))
    assert c.env_kwargs == {"mismatch_prob": 0.25} and c.episodes == 3
    a = augment.config_from_args(parse(augment, ["--policy", "oracle", "--set", "rrt.time_limit_s=2"]))
    assert a.rrt == {"time_limit_s": 2}
    e = evaluate.config_from_args(parse(evaluate, ["--method", "oracle", "--out", "x", "--set", "trials=7"]))
    assert e.trials == 7
    v = vlm_eval.config_from_args(
        parse(vlm_eval, ["--vlm", "v", "--out", "x", "--task", "box_pickup", "--set", "sets.oracle.configurations=5"])
    )
    assert v["sets"] == {"oracle": {"configurations": 5}} and v["task"] == "box_pickup"
    x = export.config_from_args(
        parse(export, ["--format", "llamafactory", "--data", "d", "--out", "o", "--set", "image_format=jpg"])
    )
    assert x.image_format == "jpg" and x.every == 1
    run = resolve_config(REPO / "configs" / "tiny.yaml", base_dir=REPO, overrides=["evaluate.trials=60"])
    assert run["evaluate"]["trials"] == 60 and run["train_vla"]["policy"] == "native_vla"  # presets inlined first
    from topovla_ms.learners.train import load_run_config

    args = parse(__import__("topovla_ms.train_vla", fromlist=["x"]), ["--data", tmp_path, "--set", "train.lr=1e-4"])
    typed = check_run(apply_cli(load_run_config(args.config, args.set), args))
    assert typed.train.lr == 1e-4 and typed.data.dirs == [str(tmp_path)]


def test_flags_over_set_over_config_on_gallery_hv_demo_and_the_recipe(tmp_path):
    """The small commands layer their settings like the others (flags over `--set` over `--config`), and
    with none given they keep the defaults their flags had."""
    import argparse

    from topovla_ms import gallery, hv_demo
    from topovla_ms.learners.vlm import llamafactory

    def parse(module, argv):
        p = argparse.ArgumentParser()
        module.add_arguments(p)
        return module.config_from_args(p.parse_args([str(a) for a in argv]))

    cfg = _yaml(tmp_path, {"points": 32, "tol": 0.01}, "h.yaml")
    assert (parse(hv_demo, []).points, parse(hv_demo, []).tol) == (64, 1e-3)
    assert (parse(hv_demo, ["--config", cfg, "--set", "points=48"]).points, parse(hv_demo, ["--config", cfg]).tol) == (
        48,
        0.01,
    )
    assert parse(hv_demo, ["--config", cfg, "--set", "points=48", "--points", "20"]).points == 20

    data = _dataset(tmp_path / "data")
    g = parse(gallery, ["--data", data])
    assert (g.data, g.out, g.tasks, g.scale) == ([data], Path("docs/prompts"), None, 2)
    cfg = _yaml(tmp_path, {"scale": 3, "tasks": ["rope_pulling"], "data": [str(tmp_path / "nowhere")]}, "g.yaml")
    g = parse(gallery, ["--config", cfg, "--set", "scale=5", "--set", "tasks=[box_pickup]", "--data", data])
    assert (g.scale, g.tasks, g.data) == (5, ["box_pickup"], [data])
    g = parse(gallery, ["--config", cfg, "--set", "scale=5", "--scale", "1", "--data", data])
    assert (g.scale, g.tasks) == (1, ["rope_pulling"])

    recipe = {"model_name_or_path": "m", "dataset_dir": "d", "lora_rank": 4, "num_gpus": 8}
    cfg = _yaml(tmp_path, {"out": "r.yaml", "recipe": recipe}, "r.yaml")
    r = parse(
        llamafactory, ["--config", cfg, "--set", "recipe.lora_rank=16", "--set", "recipe.num_gpus=2", "--gpus", "1"]
    )
    assert (r.out, r.recipe.lora_rank, r.recipe.num_gpus, r.check_dataset) == ("r.yaml", 16, 1, True)
    r = parse(llamafactory, ["--model", "m", "--data", "d", "--out", "o.yaml", "--no-check"])
    assert r.recipe == llamafactory.LlamaFactoryRecipe("m", "d", "saves/topovla-qwen3vl-lora") and not r.check_dataset
    with pytest.raises(ValueError, match="recipe: needs dataset_dir"):
        parse(llamafactory, ["--model", "m", "--out", "o.yaml"])


def _subparser(name: str):
    import argparse

    from topovla_ms.cli import build_parser

    sub = next(a for a in build_parser(name)._actions if isinstance(a, argparse._SubParsersAction))
    parser = sub.choices[name]
    return parser, {s for a in parser._actions for s in a.option_strings}


@pytest.mark.parametrize("command", sorted(set(COMMANDS) - {"tables"}))
def test_every_command_takes_config_and_set(command):
    assert {"--config", "--set"} <= _subparser(command)[1]


def test_tables_is_the_one_exception_and_says_why():
    parser, flags = _subparser("tables")  # no settings, only the results folder and the files to write
    assert "--config" not in flags and "No --config / --set" in parser.format_help()


def test_an_unknown_evaluate_method_is_named_by_the_loader(tmp_path, capsys):
    from topovla_ms.config import ConfigError
    from topovla_ms.evaluate import METHODS
    from topovla_ms.pipeline import evaluate_config

    cfg = _yaml(tmp_path, {"collect": {"episodes": 1}, "evaluate": {"methods": ["oracle", "ourz"]}})
    rc, line = _one_line(capsys, ["pipeline", "--config", cfg, "--out", tmp_path / "out"])
    assert rc == 2 and str(cfg) in line and "pipeline section 'evaluate'" in line, line
    assert f"methods[1]: 'ourz' is not one of {list(METHODS)}" in line, line
    assert not (tmp_path / "out").exists()
    with pytest.raises(ConfigError, match="methods: expected a list, got 'oracle'"):
        evaluate_config({"methods": "oracle"})
    names, ev = evaluate_config({"methods": ["oracle", "base"], "trials": 3})
    assert names == ["oracle", "base"] and ev.trials == 3
    assert evaluate_config({})[0] == ["base", "peek", "ours"]  # the default set, unchanged


def test_a_pipeline_top_level_error_names_the_file(tmp_path, capsys):
    for i, (bad, expect) in enumerate(
        [
            ({"colect": {"episodes": 1}}, "unknown pipeline config keys ['colect']"),
            ({"collect": {"episodes": 1}, "jobs": "many"}, "jobs: expected an int"),
            ({"collect": [1]}, "section 'collect' must be a mapping"),
        ]
    ):
        cfg = _yaml(tmp_path, bad, f"p{i}.yaml")
        rc, line = _one_line(capsys, ["pipeline", "--config", cfg, "--out", tmp_path / "out"])
        assert rc == 2 and line.startswith(f"topovla pipeline: error: {cfg}: ") and expect in line, line
    tiny = REPO / "configs" / "tiny.yaml"
    rc, line = _one_line(capsys, ["pipeline", "--config", tiny, "--set", "evaluat.trials=3", "--out", tmp_path / "out"])
    assert rc == 2 and f"{tiny}: unknown pipeline config keys ['evaluat']" in line, line
    assert not (tmp_path / "out").exists()


def test_the_model_section_is_checked_against_the_registered_policys_dataclass():
    from topovla_ms.config import ConfigError
    from topovla_ms.learners import factory
    from topovla_ms.learners.train import build_run
    from topovla_ms.train_vla import VLADataConfig
    from topovla_ms.train_vlm import VLMDataConfig

    vla = build_run({"model": {"chunk_size": 4}}, VLADataConfig, default_policy="native_vla")
    assert type(vla.model).__name__ == "NativeVLAConfig" and vla.model.chunk_size == 4
    with pytest.raises(ConfigError, match=r"model: unknown key\(s\) \['chunk_size'\]"):  # a VLA key on the VLM
        build_run({"model": {"chunk_size": 4}}, VLMDataConfig, default_policy="native_vlm")
    with pytest.raises(ConfigError, match="unknown policy type 'native_vlx'"):
        build_run({"policy": "native_vlx"}, VLMDataConfig, default_policy="native_vlm")

    factory.register("test_tiny_vla", factory.PolicySpec("vla", f"{__name__}:TinyPolicyConfig", "x:y", "x:y"))
    try:
        run = build_run({"policy": "test_tiny_vla", "model": {"width": "8"}}, VLADataConfig, default_policy="x")
        assert run.model == TinyPolicyConfig(width=8)
        with pytest.raises(ConfigError, match="model.width: expected an int"):
            build_run({"policy": "test_tiny_vla", "model": {"width": "wide"}}, VLADataConfig, default_policy="x")
        with pytest.raises(ConfigError, match="model: width must be >= 1"):  # its __post_init__, named
            build_run({"policy": "test_tiny_vla", "model": {"width": 0}}, VLADataConfig, default_policy="x")
    finally:
        factory.POLICIES.pop("test_tiny_vla")


@dataclass
class TinyPolicyConfig:
    """A policy config registered by the test above."""

    type: str = "test_tiny_vla"
    width: int = 4

    def __post_init__(self) -> None:
        if self.width < 1:
            raise ValueError(f"width must be >= 1, got {self.width}")


def test_checkpoint_configs_written_as_dicts_still_load(tmp_path):
    """Checkpoints store their model config as the plain `config.json` dict; `config.build` reads them back
    (lists for tuples, ints for floats) into the same dataclass."""
    import json

    from topovla_ms.config import build, to_dict
    from topovla_ms.learners.vla.configuration_native import NativeVLAConfig
    from topovla_ms.learners.vlm.configuration_native import NativePeekVLMConfig

    for cfg in (NativeVLAConfig(encoder_channels=(16, 32), image_size=32, dim=32, heads=2), NativePeekVLMConfig()):
        saved = json.loads(json.dumps(to_dict(cfg)))
        assert build(type(cfg), saved) == cfg
    old = {"type": "native_vla", "encoder_channels": [32, 64, 128], "mlp_ratio": 4, "dropout": 0, "extra": {}}
    assert build(NativeVLAConfig, old).mlp_ratio == 4.0
