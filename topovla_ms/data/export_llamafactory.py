"""Export a dataset folder as LLaMA-Factory multimodal sharegpt data for the VLM's two call types.

Output folder (pass it as LLaMA-Factory's `dataset_dir`; image paths are relative to it, which is
LLaMA-Factory's default `media_dir`):
```
dataset_info.json          two entries: {name}_hv and {name}_waypoints (formatting "sharegpt")
{name}_hv.json             [{"messages": [user "<image>...", assistant "<hv>k</hv>"], "images": [...]}]
{name}_waypoints.json      [{"messages": [user "<image>...", assistant "<wp>(x,y),...</wp>"], "images": [...]}]
images/<dataset>/<episode>/<t>.png   raw (unprompted) frames, shared by both files
```
h^v examples pair an observation with its simulator label (frames whose h^v is not well defined,
`hv_valid = False`, are skipped); waypoint examples pair (observation, instruction, h^v, h*) with the
frame's waypoints, an empty `<wp></wp>` for nominal frames (Sec. V-C). Answers use the text formats of
`topovla_ms.prompts` (`format_hv`, `format_waypoints`); the question texts are the ones the deployed VLM
is asked (`hv_question`, `waypoint_question`), so training and inference prompts cannot drift apart.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from topovla_ms.data.format import SOURCES
from topovla_ms.data.loader import iter_frames

IMAGE_TOKEN = "<image>"


@dataclass
class LlamaFactoryExportConfig:
    """Which frames become VLM examples and how images are written."""

    name: str = "topovla"  # dataset names in dataset_info.json: {name}_hv, {name}_waypoints
    every: int = 1  # keep every n-th observation (consecutive frames are near-duplicates)
    image_size: tuple[int, int] | None = None  # (H, W) resize; None keeps the recorded size
    image_format: str = "png"  # "png" (lossless) or "jpg"
    success_only: bool = True
    sources: tuple[str, ...] | None = None
    hv_valid_only: bool = True  # skip h^v examples whose label is ill-defined
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if self.image_format not in ("png", "jpg"):
            raise ValueError(f"image_format must be 'png' or 'jpg', got {self.image_format!r}")
        if self.sources is not None and set(self.sources) - set(SOURCES):
            raise ValueError(f"unknown sources {sorted(set(self.sources) - set(SOURCES))}; valid: {SOURCES}")
        if not self.name or "/" in self.name:
            raise ValueError(f"invalid dataset name {self.name!r}")


def default_questions() -> tuple[Callable[[str], str], Callable[[str, int, int], str]]:
    """The deployed VLM's question texts (`topovla_ms.prompts`, which every VLM adapter asks too)."""
    from topovla_ms import prompts

    return prompts.hv_question, prompts.waypoint_question


def _sharegpt(question: str, answer: str, image: str) -> dict:
    return {
        "messages": [{"role": "user", "content": IMAGE_TOKEN + question}, {"role": "assistant", "content": answer}],
        "images": [image],
    }


def _dataset_info_entry(file_name: str) -> dict:
    return {
        "file_name": file_name,
        "formatting": "sharegpt",
        "columns": {"messages": "messages", "images": "images"},
        "tags": {"role_tag": "role", "content_tag": "content", "user_tag": "user", "assistant_tag": "assistant"},
    }


def export_llamafactory(
    data_dirs: str | Path | Sequence[str | Path],
    out: str | Path,
    cfg: LlamaFactoryExportConfig | None = None,
    *,
    questions: tuple[Callable[[str], str], Callable[[str, int, int], str]] | None = None,
) -> dict:
    """Write both example files, their images and `dataset_info.json`; returns example counts."""
    from topovla_ms.data.format import Dataset
    from topovla_ms.outdir import check_not_overlapping, staged_output

    cfg = cfg or LlamaFactoryExportConfig()
    hv_q, wp_q = questions or default_questions()

    final = Path(out)
    dirs = [Path(data_dirs)] if isinstance(data_dirs, (str, Path)) else [Path(d) for d in data_dirs]
    check_not_overlapping(final, dirs)  # before reading anything: --out must never be (part of) the input
    for d in dirs:
        Dataset(d)  # every input opens before the output is touched
    # written into a temporary sibling and swapped in at the end: a failed export leaves the old --out as it was
    with staged_output(final, overwrite=cfg.overwrite, inputs=dirs) as out:
        return _write_llamafactory(dirs, out, cfg, hv_q, wp_q)


def _write_llamafactory(dirs: list[Path], out: Path, cfg: LlamaFactoryExportConfig, hv_q, wp_q) -> dict:
    import cv2

    from topovla_ms.prompts import format_hv, format_waypoints

    tags = {}
    for i, d in enumerate(dirs):  # a short, unique folder per input dataset
        tag = d.resolve().name or f"d{i}"
        tags[d] = tag if tag not in tags.values() else f"{tag}_{i}"
    hv_examples: list[dict] = []
    wp_examples: list[dict] = []
    n_images = 0
    params = [cv2.IMWRITE_PNG_COMPRESSION, 3] if cfg.image_format == "png" else [cv2.IMWRITE_JPEG_QUALITY, 95]
    for d in dirs:
        for fr in iter_frames(
            d, every=cfg.every, success_only=cfg.success_only, sources=cfg.sources, image_size=cfg.image_size
        ):
            rel = Path("images") / tags[d] / Path(fr.episode).stem / f"{fr.frame_index:05d}.{cfg.image_format}"
            path = out / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), np.ascontiguousarray(fr.image[..., ::-1]), params):
                raise OSError(f"could not write {path}")
            n_images += 1
            if fr.hv_valid or not cfg.hv_valid_only:
                hv_examples.append(_sharegpt(hv_q(fr.instruction), format_hv(fr.hv), rel.as_posix()))
            wp_examples.append(
                _sharegpt(wp_q(fr.instruction, fr.hv, fr.h_star), format_waypoints(fr.waypoints), rel.as_posix())
            )
    if not n_images:
        raise ValueError(f"no frames to export in {[str(d) for d in dirs]}")
    files = {f"{cfg.name}_hv": hv_examples, f"{cfg.name}_waypoints": wp_examples}
    info = {}
    for key, examples in files.items():
        (out / f"{key}.json").write_text(json.dumps(examples, indent=1, ensure_ascii=False))
        info[key] = _dataset_info_entry(f"{key}.json")
    (out / "dataset_info.json").write_text(json.dumps(info, indent=2))
    return {"images": n_images, "hv_examples": len(hv_examples), "waypoint_examples": len(wp_examples)}
