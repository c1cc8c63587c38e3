"""`topovla pipeline`: the paper end to end, each stage cached and resumable.

    collect D_nominal -> train pi_base -> Algorithm 1 (D_corr, D_cont) -> train the VLM
    -> train the final VLA on D_train (prompts drawn) -> [PEEK's VLM and VLA] -> evaluate -> report

One YAML (configs/quickstart.yaml is the embedded default) names a preset per stage and overrides on top
of it; the fully resolved section of each stage is what its cache key hashes, so editing a preset file
re-runs the stages that read it and everything downstream (see `topovla_ms.stages`). `--only STAGE` runs
one stage (its inputs must be done); `--force STAGE` re-runs one.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

import yaml

from topovla_ms.config import add_set_argument
from topovla_ms.stages import Stage, StageOutcome, read_marker, run_stages

DEFAULT_CONFIG = "configs/quickstart.yaml"
STAGE_NAMES = (
    "collect",
    "train_base",
    "augment",
    "train_vlm",
    "eval_vlm",
    "train_vla",
    "train_peek_vlm",
    "train_peek_vla",
    "train_peek_vlm_dtrain",
    "train_peek_vla_dtrain",
    "evaluate",
)
VLM_STAGES = ("train_vlm", "train_peek_vlm", "train_peek_vlm_dtrain")
TRAIN_STAGES = ("train_base", "train_vla", "train_peek_vla", "train_peek_vla_dtrain", *VLM_STAGES)


@dataclass
class PipelineConfig:
    """The top level of a pipeline YAML. Each stage section is that stage's own config tree, typed when the
    pipeline is checked (`check_section`): `collect.CollectConfig`, `augment.AugmentConfig`, a
    `learners.train.TrainRunConfig` (+ `TrainVLAStage` / `TrainVLMStage`) per training stage,
    `vlm_eval.EvalVLMConfig`, `evaluate.EvalConfig` + ``methods``. A ``preset:`` key in a section names a
    YAML file the section is written over (`resolve_config`)."""

    out_dir: str = "runs/quickstart"
    task: str = "box_pickup"
    seed: int = 0  # pipeline seed 0-9 (topovla_ms.splits.apply_pipeline_seed)
    jobs: int = 1  # stages run at once when independent
    collect: dict[str, Any] | None = None
    train_base: dict[str, Any] | None = None
    augment: dict[str, Any] | None = None
    train_vlm: dict[str, Any] | None = None
    eval_vlm: dict[str, Any] | None = None
    train_vla: dict[str, Any] | None = None
    train_peek_vlm: dict[str, Any] | None = None
    train_peek_vla: dict[str, Any] | None = None
    train_peek_vlm_dtrain: dict[str, Any] | None = None
    train_peek_vla_dtrain: dict[str, Any] | None = None
    evaluate: dict[str, Any] | None = None


@dataclass
class TrainVLAStage:
    """What the pipeline's ``train_vla`` section adds to a VLA run config."""

    init: Literal["scratch", "base"] = "scratch"  # base: fine-tune pi_base (its weights and statistics)


@dataclass
class TrainVLMStage:
    """What the pipeline's ``train_vlm`` section adds to a VLM run config."""

    hv_configurations: dict[str, Any] | None = None  # `vlm_eval.HvConfigurationsConfig` keys

    def __post_init__(self) -> None:
        if self.hv_configurations:
            from topovla_ms.config import check_fields
            from topovla_ms.vlm_eval import HvConfigurationsConfig

            self.hv_configurations = check_fields(HvConfigurationsConfig, self.hv_configurations, "hv_configurations")


STAGE_KEYS: dict[str, type] = {"train_vla": TrainVLAStage, "train_vlm": TrainVLMStage}


# ------------------------------------------------------------------------------------------ config


def _deep_update(base: dict, over: Mapping) -> dict:
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _deep_update(base[k], v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def _read_yaml(path: str | Path) -> dict:
    from topovla_ms.config import read_yaml

    return read_yaml(path)


REPO_ROOT = Path(__file__).resolve().parents[1]


def _find_preset(preset: str, roots: list[Path]) -> Path:
    p = Path(preset)
    if p.is_absolute():
        return p
    for root in roots:
        if (root / p).is_file():
            return root / p
    raise FileNotFoundError(f"preset {preset} not found under {[str(r) for r in roots]}")


def resolve_config(
    path_or_dict: str | Path | Mapping[str, Any],
    base_dir: Path | None = None,
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
) -> dict:
    """Load the pipeline YAML and inline each stage's `preset` file, so the result is self-contained, then
    apply ``--set a.b=c`` overrides to the resolved tree (``evaluate.trials=60``, ``train_vla.train.steps=5``).

    Relative presets are looked up in `base_dir` (default: the working directory), then beside the config
    file's folder's parent (presets are written relative to the repository root), then in this checkout."""
    from topovla_ms.config import ConfigError, apply_overrides, check_fields

    roots = [base_dir or Path.cwd()]
    if isinstance(path_or_dict, Mapping):
        cfg = copy.deepcopy(dict(path_or_dict))
        where = ""
    else:
        cfg = _read_yaml(path_or_dict)
        roots.append(Path(path_or_dict).resolve().parent.parent)
        where = f"{path_or_dict}: "  # top-level errors name the file, as the section errors do
    roots.append(REPO_ROOT)
    _check_top_level(cfg, where)
    for stage in STAGE_NAMES:
        section = cfg.get(stage)
        if section is None:
            continue
        if not isinstance(section, Mapping):
            raise ValueError(f"{where}section {stage!r} must be a mapping")
        section = dict(section)
        preset = section.pop("preset", None)
        if preset is not None:
            section = _deep_update(_read_yaml(_find_preset(preset, roots)), section)
        cfg[stage] = section
    if overrides:
        cfg = apply_overrides(cfg, overrides)
        _check_top_level(cfg, where)
    try:
        check_fields(PipelineConfig, cfg)  # the top level's types; each stage's section is checked by its stage
    except ConfigError as e:
        raise ConfigError(f"{where}{e}") from None
    cfg.setdefault("task", "box_pickup")
    cfg.setdefault("seed", 0)
    cfg.setdefault("out_dir", "runs/quickstart")
    return cfg


def _check_top_level(cfg: Mapping[str, Any], where: str = "") -> None:
    allowed = [f.name for f in fields(PipelineConfig)]
    unknown = sorted(set(cfg) - set(allowed))
    if unknown:
        raise ValueError(f"{where}unknown pipeline config keys {unknown}; allowed: {allowed}")


# ------------------------------------------------------------------------------------------ stages


def _stage_collect(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    from topovla_ms.collect import CollectConfig, collect
    from topovla_ms.config import load_config

    cfg = load_config(CollectConfig, {**section, "out": str(out / "data"), "resume": True})
    summary = collect(cfg)
    if summary.total_successful == 0:
        raise RuntimeError(f"collection stored no successful episode of {summary.total_episodes}: nothing to train on")
    return {
        "successful": summary.total_successful,
        "episodes": summary.total_episodes,
        "episodes_per_minute": summary.episodes_per_minute,
    }


def _train(kind: str, section: dict, data_dirs: list[Path], out: Path, init_from: Path | None = None) -> dict:
    """Run `topovla train-vla` / `train-vlm`'s function on `data_dirs`, checkpoints in `out` (resumable;
    ``init_from``: start from that checkpoint's weights unless `out` already holds a checkpoint to resume)."""
    if kind == "vla":
        from topovla_ms.train_vla import train_vla as train_fn
    else:
        from topovla_ms.train_vlm import train_vlm as train_fn

    run = copy.deepcopy(section)
    run.setdefault("train", {})["output_dir"] = str(out)
    run.setdefault("data", {})["dirs"] = [str(d) for d in data_dirs]
    from topovla_ms.learners.train import find_resume_checkpoint

    if init_from is not None and find_resume_checkpoint(out) is None:
        res = train_fn(run, init_from=init_from)
    else:
        res = train_fn(run, resume=True)
    return {
        "step": res.step,
        "last_loss": res.last_loss,
        "checkpoint": str(res.checkpoint),
        **({"init_from": str(init_from)} if init_from is not None else {}),
    }


def _stage_train_base(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    return _train("vla", section, [inputs["collect"] / "data"], out)


def _stage_augment(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    from topovla_ms.augment import AugmentConfig, run_augment
    from topovla_ms.config import load_config

    cfg = load_config(
        AugmentConfig, {**section, "out": str(out / "data"), "resume": True, "policy": str(inputs["train_base"])}
    )
    return dict(run_augment(cfg))


def _training_sets(inputs: Mapping[str, Path]) -> list[Path]:
    """D_train = D_nominal + D_corr + D_cont; augmentation folders with no stored episode (Rope Pulling never
    leaves h* = 0) are skipped rather than handed to the loader."""
    from topovla_ms.data.format import Dataset

    dirs = [inputs["collect"] / "data"]
    for manifest in sorted((inputs["augment"] / "data").glob("**/manifest.json")):
        if Dataset(manifest.parent).stored():
            dirs.append(manifest.parent)
    return dirs


def _stage_train_vlm(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    """f_hv and f_way on D_train; with ``hv_configurations`` also h^v-only rows from that many random
    simulator-labelled configurations (sampled into ``out/hv_configs``, seeds disjoint from eval_vlm's)."""
    section, own = split_train_section("train_vlm", section)
    hv_cfg = own.hv_configurations
    summary: dict[str, Any] = {}
    if hv_cfg:
        from topovla_ms.vlm_eval import default_mismatch_prob, sample_configurations

        hv_cfg = dict(hv_cfg)
        task = hv_cfg.pop("task")
        share = float(hv_cfg.pop("share", 0.25))
        n = int(hv_cfg.pop("configurations", 200))
        hv_cfg.setdefault("seed", 300_000)
        hv_cfg.setdefault("mismatch_prob", default_mismatch_prob(task))
        folder = sample_configurations(task, n, out=out / "hv_configs", progress=True, **hv_cfg)
        section.setdefault("data", {})["hv_frames"] = {"dirs": [str(folder)], "share": share}
        summary["hv_configurations"] = n
    return {**_train("vlm", section, _training_sets(inputs), out), **summary}


def _stage_eval_vlm(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    """Table II: the trained VLM's h^v accuracy on unseen configurations sampled into `out/configs` (plus any
    `data` folders, e.g. held-out prompted episodes, for waypoint error); see `topovla_ms.vlm_eval`."""
    from topovla_ms.vlm_eval import run_eval_vlm_section

    return run_eval_vlm_section(section, inputs["train_vlm"], out, policy=inputs.get("train_base"))


def _stage_train_vla(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    """Ours' VLA on D_train. ``init: scratch`` initialises it like the base policy (from scratch / the
    pretrained backbone); ``init: base`` fine-tunes pi_base (its weights and normalisation statistics), so
    the nominal skill is kept and the extra steps go to the prompted frames (docs/LEARNERS.md)."""
    section, own = split_train_section("train_vla", section)
    return _train(
        "vla", section, _training_sets(inputs), out, init_from=inputs["train_base"] if own.init == "base" else None
    )


def _stage_train_peek_vlm(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    return _train("vlm", section, [inputs["collect"] / "data"], out)


def _stage_train_peek_vla(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    return _train("vla", section, [inputs["collect"] / "data"], out)


def _stage_evaluate(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    from topovla_ms.evaluate import MethodSpec, evaluate

    names, cfg = evaluate_config(section)
    ckpt = {k: str(v) for k, v in inputs.items()}
    specs = []
    for name in names:
        if name == "base":
            specs.append(MethodSpec("base", vla=ckpt["train_base"]))
        elif name == "ours":
            specs.append(MethodSpec("ours", vla=ckpt["train_vla"], vlm=ckpt["train_vlm"]))
        elif name == "ours-noprompt":
            specs.append(MethodSpec("ours-noprompt", vla=ckpt["train_vla"]))
        elif name == "peek-train":
            specs.append(MethodSpec("peek-train", vla=ckpt["train_peek_vla_dtrain"], vlm=ckpt["train_peek_vlm_dtrain"]))
        elif name == "ours-gt":
            specs.append(MethodSpec("ours-gt", vla=ckpt["train_vla"]))
        elif name == "peek":
            if "train_peek_vla" not in ckpt:
                raise ValueError("method 'peek' needs the train_peek_vlm and train_peek_vla sections")
            specs.append(MethodSpec("peek", vla=ckpt["train_peek_vla"], vlm=ckpt["train_peek_vlm"]))
        elif name == "oracle":
            specs.append(MethodSpec("oracle"))
        else:
            raise ValueError(f"unknown method {name!r}")
    paths = evaluate(cfg, specs, out)
    return {"report": str(paths["markdown"]), "results": str(paths["json"])}


def _stage_train_peek_vlm_dtrain(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    return _train("vlm", section, _training_sets(inputs), out)


def _stage_train_peek_vla_dtrain(section: dict, inputs: Mapping[str, Path], out: Path) -> dict:
    return _train("vla", section, _training_sets(inputs), out)


# How each training stage reads its data: pi_base sees raw nominal frames, our VLA sees our prompts drawn,
# PEEK's VLA sees PEEK's masked + path-drawn frames, PEEK's VLM learns PEEK's paths and masking points.
_DATA_MODES: dict[str, dict[str, Any]] = {
    "train_base": {"draw_prompts": False},
    "train_vla": {"draw_prompts": True},
    "train_peek_vla": {"draw_prompts": True, "prompts": "peek"},
    "train_peek_vlm": {"targets": "peek"},
    "train_peek_vla_dtrain": {"draw_prompts": True, "prompts": "peek"},
    "train_peek_vlm_dtrain": {"targets": "peek"},
}

_FNS = {
    "collect": (_stage_collect, ()),
    "train_base": (_stage_train_base, ("collect",)),
    "augment": (_stage_augment, ("train_base",)),
    "train_vlm": (_stage_train_vlm, ("collect", "augment")),
    "eval_vlm": (_stage_eval_vlm, ("train_vlm",)),
    "train_vla": (_stage_train_vla, ("collect", "train_base", "augment")),
    "train_peek_vlm": (_stage_train_peek_vlm, ("collect",)),
    "train_peek_vla": (_stage_train_peek_vla, ("collect",)),
    # PEEK on D_train (method `peek-train`): the paper does not say which data PEEK was trained on
    "train_peek_vlm_dtrain": (_stage_train_peek_vlm_dtrain, ("collect", "augment")),
    "train_peek_vla_dtrain": (_stage_train_peek_vla_dtrain, ("collect", "augment")),
}


def build_stages(cfg: Mapping[str, Any]) -> list[Stage]:
    """The stages present in `cfg`, in pipeline order, each with its resolved section."""
    from topovla_ms.splits import apply_pipeline_seed

    stages: list[Stage] = []
    present = [s for s in STAGE_NAMES if cfg.get(s) is not None]
    for name in present:
        section = copy.deepcopy(dict(cfg[name]))
        if name in _DATA_MODES:  # what the stage reads is part of its (hashed) section, not hidden in code
            section.setdefault("data", {}).update(_DATA_MODES[name])
        if name == "collect":
            section = {"task": cfg["task"], **section}
        # pipeline seed k: other demonstrations, Algorithm 1 draws and initialisations; same evaluation seeds
        section = apply_pipeline_seed(name, section, cfg["seed"])
        if name in ("augment", "eval_vlm"):
            section = {"task": cfg["task"], **section}
        if name == "train_vlm" and section.get("hv_configurations"):
            section["hv_configurations"] = {"task": cfg["task"], **section["hv_configurations"]}
        if name == "evaluate":
            from topovla_ms.evaluate import EvaluateStage

            section = {"task": cfg["task"], **section}
            methods = section.get("methods", EvaluateStage().methods)
            if not isinstance(methods, list):  # reported, naming the key, by `validate_stages`
                methods = []
            deps = {
                "base": ["train_base"],
                "ours": ["train_vla", "train_vlm"],
                "ours-gt": ["train_vla"],
                "ours-noprompt": ["train_vla"],
                "peek": ["train_peek_vla", "train_peek_vlm"],
                "peek-train": ["train_peek_vla_dtrain", "train_peek_vlm_dtrain"],
                "oracle": [],
            }
            need = sorted({d for m in methods if isinstance(m, str) for d in deps.get(m, [])}, key=STAGE_NAMES.index)
            missing = [d for d in need if d not in present]
            if missing:
                raise ValueError(f"evaluate's methods {methods} need the stages {missing}, absent from the config")
            stages.append(Stage(name, _stage_evaluate, section, deps=need))
            continue
        fn, deps = _FNS[name]
        if name == "eval_vlm" and "rollout" in (section.get("sets") or {}):
            deps = ("train_base", *deps)  # frames from pi_base's closed-loop rollouts
        missing = [d for d in deps if d not in present]
        if missing:
            raise ValueError(f"stage {name!r} needs {missing}, absent from the config")
        stages.append(Stage(name, fn, section, deps=deps))
    return stages


_VALIDATE_DIR = "<checked before the run>"  # stand-in for paths only known when a stage runs


def split_train_section(name: str, section: Mapping[str, Any]) -> tuple[dict, Any]:
    """A training stage's section -> (its plain run config, the stage's own keys typed: `STAGE_KEYS`)."""
    from topovla_ms.config import build

    run = copy.deepcopy(dict(section))
    cls = STAGE_KEYS.get(name)
    own = {f.name: run.pop(f.name) for f in fields(cls) if f.name in run} if cls else {}
    return run, build(cls, own) if cls else None


def evaluate_config(section: Mapping[str, Any]) -> tuple[list[str], Any]:
    """The ``evaluate`` section -> (method names, `EvalConfig`); ``methods`` is `evaluate.EvaluateStage`'s,
    the rest `EvalConfig`'s, both checked by the loader."""
    from topovla_ms.config import build, load_config
    from topovla_ms.evaluate import EvalConfig, EvaluateStage

    s = dict(section)
    own = build(EvaluateStage, {f.name: s.pop(f.name) for f in fields(EvaluateStage) if f.name in s})
    return list(own.methods), load_config(EvalConfig, s)


def check_section(name: str, section: Mapping[str, Any]) -> Any:
    """One stage's resolved section built into its typed config, the way the stage builds it, with stand-ins
    for the folders only known when it runs: unknown keys, wrong types and failed checks raise here."""
    from topovla_ms.config import load_config

    s = copy.deepcopy(dict(section))
    if name == "collect":
        from topovla_ms.collect import CollectConfig

        return load_config(CollectConfig, {**s, "out": _VALIDATE_DIR, "resume": True})
    if name == "augment":
        from topovla_ms.augment import AugmentConfig

        return load_config(AugmentConfig, {**s, "out": _VALIDATE_DIR, "resume": True, "policy": "oracle"})
    if name in TRAIN_STAGES:
        run, own = split_train_section(name, s)
        for key, sub, value in (("data", "dirs", [_VALIDATE_DIR]), ("train", "output_dir", _VALIDATE_DIR)):
            if run.get(key) is None:
                run[key] = {}
            if isinstance(run[key], Mapping):  # (anything else is reported by check_run)
                run[key] = {**run[key], sub: value}
        if name in VLM_STAGES:
            from topovla_ms.train_vlm import check_run
        else:
            from topovla_ms.train_vla import check_run
        return check_run(run), own
    if name == "eval_vlm":
        from topovla_ms.vlm_eval import check_eval_vlm_section

        return check_eval_vlm_section(s)
    if name == "evaluate":
        return evaluate_config(s)
    raise ValueError(f"unknown stage {name!r}")


def validate_stages(stages: list[Stage], where: str = "") -> None:
    """Check every stage's whole section before any stage runs (`check_section`), so a typo in a late
    section (``evaluate.trails``) stops the run at once instead of after hours of earlier stages."""
    if not stages:
        raise ValueError(f"the pipeline config has no stage section; nothing to run (stages: {', '.join(STAGE_NAMES)})")
    for stage in stages:
        try:
            check_section(stage.name, stage.section)
        except (ValueError, KeyError, TypeError) as e:
            msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            prefix = f"{where}: " if where else ""
            raise ValueError(f"{prefix}pipeline section {stage.name!r}: {msg}") from None


def run_pipeline(
    config: str | Path | Mapping[str, Any],
    *,
    out_dir: str | Path | None = None,
    only: list[str] | None = None,
    force: list[str] = (),
    jobs: int | None = None,
    seed: int | None = None,
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
) -> list[StageOutcome]:
    """Run (or resume) the pipeline; `jobs` stages may run at once (default: the config's `jobs`, else 1);
    `seed`: the pipeline seed, overriding the config's (`topovla_ms.splits.apply_pipeline_seed`);
    `overrides`: ``--set a.b=c`` on the resolved tree (`resolve_config`)."""
    cfg = resolve_config(config, overrides=overrides)
    if seed is not None:
        cfg["seed"] = seed
    stages = build_stages(cfg)
    # the whole config, before anything runs or is written
    validate_stages(stages, where="" if isinstance(config, Mapping) else str(config))
    jobs = cfg.get("jobs", 1) if jobs is None else jobs
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    root = Path(out_dir or cfg["out_dir"])
    root.mkdir(parents=True, exist_ok=True)
    (root / "pipeline_config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    t0 = time.time()
    outcomes = run_stages(stages, root, only=only, force=force, jobs=jobs)
    report = root / "evaluate" / "report.md"
    if report.is_file():
        shutil.copy(report, root / "report.md")
        for name in ("success.png", "results.json", "trials.csv"):
            if (root / "evaluate" / name).is_file():
                shutil.copy(root / "evaluate" / name, root / name)
    for name in ("table2.json", "table2.md"):  # Table II per held-out set (`topovla tables` reads table2.json)
        if (root / "eval_vlm" / name).is_file():
            shutil.copy(root / "eval_vlm" / name, root / name)
    write_timings(root, outcomes, time.time() - t0)
    return outcomes


def write_timings(root: Path, outcomes: list[StageOutcome], call_seconds: float) -> dict:
    """``timings.json``: each stage's own run time from its marker (also for a stage this call found
    cached, so a resumed run still reports what every stage cost), whether this call ran it, and the sums."""
    stages = {}
    for o in outcomes:
        marker = read_marker(o.path) or {}
        stages[o.name] = {
            "seconds": float(marker.get("seconds", o.seconds)),
            "ran_in_this_call": not o.skipped,
            "skipped": o.skipped,
        }
    out = stages | {"total_stage_seconds": sum(v["seconds"] for v in stages.values()), "total": call_seconds}
    (root / "timings.json").write_text(json.dumps(out, indent=2))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG, help="pipeline YAML (default: %(default)s)")
    p.add_argument("--out", help="output folder (default: the config's out_dir)")
    add_set_argument(p, "evaluate.trials=60", what="entry of the resolved config (presets inlined)")
    p.add_argument("--only", action="append", choices=STAGE_NAMES, help="run only this stage (repeatable)")
    p.add_argument("--force", action="append", default=[], choices=STAGE_NAMES, help="re-run this stage")
    p.add_argument("--jobs", type=int, help="stages run at once when independent (default: the config's jobs)")
    p.add_argument(
        "--seed",
        type=int,
        help="pipeline seed 0-9: other demonstrations, Algorithm 1 draws and "
        "initialisations, same evaluation seeds (default: the config's seed)",
    )


def run(args: argparse.Namespace) -> int:
    outcomes = run_pipeline(
        args.config,
        out_dir=args.out,
        only=args.only,
        force=args.force,
        jobs=args.jobs,
        seed=args.seed,
        overrides=list(args.overrides),
    )
    print("\n[pipeline] stages:")
    for o in outcomes:
        state = "cached" if o.skipped else f"{o.seconds:.0f} s"
        print(f"  {o.name:<15} {state:>8}  {o.path}")
    root = outcomes[-1].path.parent if outcomes else None
    if root is not None and (root / "report.md").is_file():
        print()
        print((root / "report.md").read_text())
    return 0
