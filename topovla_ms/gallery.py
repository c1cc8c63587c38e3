"""`topovla gallery`: example prompted observations for every task in recorded datasets, so a reader sees
the conventions on the pictures the policies really learn from.

``topovla gallery --data <collect>/data <augment>/data [--out docs/prompts]`` writes, per task found in the
data, ``{task}_correction.png`` and ``{task}_continuation.png`` (frame 0 of Algorithm 1's first successful
D_corr / D_cont episode, with its stored waypoints drawn by the function the training loader and the
evaluator use) and ``{task}_peek.png`` (a D_nominal frame with the labels PEEK's VLA is trained on), each a
panel *observation | prompted observation*, plus ``index.md`` with the VLM text target of every panel and a
line for every kind of panel the data does not hold. Nothing here knows a task: what a task's pictures look
like is what its recorded episodes hold.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from topovla_ms.config import ConfigError, add_set_argument
from topovla_ms.peek import PeekLabelConfig, draw_peek, format_peek, peek_labels
from topovla_ms.prompts import Camera, draw_prompt, format_waypoints

# panel kind -> (the episode source it is drawn from, its caption, what the data must hold for it)
KINDS: dict[str, tuple[str, str, str]] = {
    "correction": ("correction", "h^v correction (cyan)", "successful correction episode with a prompt on frame 0"),
    "continuation": (
        "continuation",
        "task continuation (green)",
        "successful continuation episode with a prompt on frame 0",
    ),
    "peek": ("nominal", "PEEK (mask + red gradient path)", "successful nominal episode with object points"),
}


def panel(before: np.ndarray, after: np.ndarray, caption: str, scale: int = 2) -> np.ndarray:
    """``before | after`` side by side, enlarged (nearest neighbour, so the pixels the policy sees stay
    visible), captioned."""
    row = np.concatenate([before, np.full((before.shape[0], 4, 3), 255, np.uint8), after], axis=1)
    row = cv2.resize(row, (row.shape[1] * scale, row.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    bar = np.full((28, row.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, caption, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([bar, row], axis=0)


def _short(path: Path) -> str:
    """An episode file named by its last three path parts (run / dataset / file), not a machine's paths."""
    return "/".join(path.parts[-3:])


def _first_episode(datasets: list, source: str, task: str, prompted: bool = False, objects: bool = False):
    """The first stored successful ``source`` episode of ``task`` (with a prompt on frame 0 if ``prompted``,
    with object points if ``objects``), in the order of the folders and their manifests: the same panel for
    the same data on every run."""
    for ds in datasets:
        for rec in ds.stored(success_only=True, sources=(source,)):
            if rec.task != task:
                continue
            ep = ds.read(rec, load_env_states=False)
            if prompted and int(ep.waypoints_len[0]) == 0:
                continue
            if objects and ep.object_points is None:
                continue
            return ep, ds.path(rec)
    return None, None


def _datasets(dirs: list[Path]) -> list:
    from topovla_ms.data.format import Dataset

    return [Dataset(d) for d in dirs]  # a folder without a manifest: FileNotFoundError naming it


def tasks_in(datasets: list) -> list[str]:
    """Every task with a stored episode in the datasets, sorted."""
    return sorted({r.task for ds in datasets for r in ds.stored(success_only=False)})


def data_panels(dirs: list[Path], scale: int = 2, tasks: list[str] | None = None) -> dict[str, list[dict]]:
    """Per task (``tasks``, default: every task in the datasets): its correction and continuation panels
    (frame 0 of the first prompted episode of each kind) and the PEEK panel of its first nominal episode
    with object points, as dicts with ``kind``, ``name``, ``image`` (RGB), ``target`` (text) and ``note``;
    a kind the data does not hold for a task is absent from its list."""
    from topovla_ms.data.loader import peek_gripper_closed

    datasets = _datasets(dirs)
    out: dict[str, list[dict]] = {}
    for task in tasks_in(datasets) if tasks is None else tasks:
        items = out.setdefault(task, [])
        for kind in ("correction", "continuation"):
            source, caption, _ = KINDS[kind]
            ep, path = _first_episode(datasets, source, task, prompted=True)
            if ep is None:
                continue
            L = int(ep.waypoints_len[0])
            wp = torch.from_numpy(ep.waypoints[0, :L].copy())
            img = draw_prompt(ep.rgb[0], wp, int(ep.prompt_kind[0]))
            items.append(
                dict(
                    kind=kind,
                    name=f"{task}_{kind}",
                    image=panel(ep.rgb[0], img, f"{task}: {caption}", scale),
                    target=format_waypoints(wp),
                    note=f"Algorithm 1's {source} episode `{_short(path)}`, frame 0 "
                    f"(h^v = {int(ep.hv[0])}, h* = {ep.h_star}, {ep.length} steps)",
                )
            )
        source, caption, _ = KINDS["peek"]
        ep, path = _first_episode(datasets, source, task, objects=True)
        if ep is None:
            continue
        cam = Camera(ep.camera_intrinsic, ep.camera_extrinsic, *ep.rgb.shape[1:3])
        label = peek_labels(
            torch.from_numpy(ep.ee_pose[..., :3].copy()),
            torch.from_numpy(ep.object_points.copy()),
            cam,
            t=0,
            gripper_closed=torch.from_numpy(peek_gripper_closed(ep.actions)),
            cfg=PeekLabelConfig(),
        )
        peek_img = draw_peek(ep.rgb[0], label, None)
        items.append(
            dict(
                kind="peek",
                name=f"{task}_peek",
                image=panel(ep.rgb[0], peek_img, f"{task}: {caption}", scale),
                target=format_peek(label),
                note=f"PEEK's training label of the {source} episode `{_short(path)}`, frame 0",
            )
        )
    return out


@dataclass
class GalleryConfig:
    """`topovla gallery`'s settings (`--config` / `--set`; the flags are shorthands on top)."""

    data: list[Path]  # dataset folders (collect + augment outputs): the recorded frames the panels show
    out: Path = Path("docs/prompts")  # output folder
    tasks: list[str] | None = None  # names in topovla_ms.tasks.TASKS; None: every task in the data
    scale: int = 2  # panel enlargement factor (nearest neighbour)

    def __post_init__(self) -> None:
        from topovla_ms.config import check_exists

        if not self.data:
            raise ValueError("data: needs at least one dataset folder")
        if self.tasks is not None:
            from topovla_ms.tasks import TASKS

            unknown = [t for t in self.tasks if t not in TASKS]
            if unknown:
                raise ValueError(f"tasks: unknown task(s) {unknown}; known: {sorted(TASKS)}")
        if self.scale < 1:
            raise ValueError(f"scale must be >= 1, got {self.scale}")
        check_exists(self.data, "data", kind="dataset folder")  # at load, before anything is drawn


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="YAML with GalleryConfig fields; flags override it")
    add_set_argument(parser, "scale=3", what="GalleryConfig field")
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        default=None,
        help="dataset folders (collect + augment outputs): panels from Algorithm 1's recorded frames (required)",
    )
    parser.add_argument("--out", type=Path, default=None, help="output folder (default docs/prompts)")
    parser.add_argument("--tasks", nargs="+", default=None, help="task names (default: every task in the data)")
    parser.add_argument(
        "--scale", type=int, default=None, help="panel enlargement factor, nearest neighbour (default: 2)"
    )


def config_from_args(args: argparse.Namespace) -> GalleryConfig:
    """`--config` (YAML), then `--set KEY=VALUE`, then the flags that were given (`config.load_config`)."""
    from topovla_ms.config import apply_overrides, build, read_yaml

    path = getattr(args, "config", None)
    tree = read_yaml(path) if path is not None else {}
    tree = apply_overrides(tree, list(getattr(args, "overrides", [])))
    flags = {"data": args.data, "out": args.out, "tasks": args.tasks, "scale": args.scale}
    tree.update({k: v for k, v in flags.items() if v is not None})
    try:
        return build(GalleryConfig, tree)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path is not None else str(e)) from None


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    found = tasks_in(_datasets(cfg.data))
    tasks = found if cfg.tasks is None else cfg.tasks
    absent = [t for t in tasks if t not in found]
    if absent:
        raise ConfigError(f"tasks: no episode of {absent} in the data {[str(d) for d in cfg.data]}; it holds {found}")
    if not tasks:
        raise ConfigError(f"data: no stored episode in {[str(d) for d in cfg.data]}")
    panels = data_panels(cfg.data, cfg.scale, tasks)
    cfg.out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Prompt gallery",
        "",
        "Written by `topovla gallery` (`topovla_ms/gallery.py`); each panel is *observation | prompted observation*",
        "at the policy's resolution, enlarged without smoothing. Conventions: `topovla_ms/prompts.py` (ours: cyan",
        "h^v correction path, green continuation arrow, alpha-blended) and `topovla_ms/peek.py` (PEEK: pixels",
        "outside squares around the masking points blacked out, path drawn opaque with a dark-to-bright red",
        "time gradient). The *target* is the VLM's text target for the panel.",
        "",
    ]
    for task in tasks:
        items = panels[task]
        lines += [f"## {task} (recorded data)", ""]
        for item in items:
            path = cfg.out / f"{item['name']}.png"
            if not cv2.imwrite(str(path), np.ascontiguousarray(item["image"][..., ::-1])):
                raise OSError(f"could not write {path}")
            print(f"wrote {path}")
            lines += [f"![{item['name']}]({item['name']}.png)", "", f"{item['note']}. Target: `{item['target']}`", ""]
        have = {item["kind"] for item in items}
        for kind, (_, _, needs) in KINDS.items():
            if kind not in have:
                lines += [f"No {kind} panel: the data holds no {needs} of this task.", ""]
    (cfg.out / "index.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {cfg.out / 'index.md'}")
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    sys.exit(run(p.parse_args()))
