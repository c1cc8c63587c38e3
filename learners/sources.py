"""Extra training data beside the simulation replay buffer: LeRobot recordings, human h^v labels and
simulator-labelled h^v configurations.

Real-world adaptation (paper, Sec. VI-D): the VLA is further fine-tuned on a few real trajectories read
from the LeRobot v3 format, and the VLM's training set gets human-labelled h^v images (about 5% of its
data). Both become in-memory TensorDicts with the training-batch fields of docs/CONTRACTS.md, sampled
by `TensorDictSampler` and mixed into the main buffer at a fixed per-batch share by `MixedSampler`.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from topovla_ms.peek import PEEK_KEYS  # noqa: F401  (the fields a PEEK training set needs; train_vlm reads them here)


class TensorDictSampler:
    """Uniform random rows of an in-memory TensorDict, with the replay buffer's ``sample()`` interface."""

    def __init__(self, data: TensorDict, batch_size: int, seed: int = 0) -> None:
        if data.batch_size[0] == 0:
            raise ValueError("cannot sample from an empty dataset")
        self.data, self.batch_size = data, int(batch_size)
        self.generator = torch.Generator().manual_seed(int(seed))

    def __len__(self) -> int:
        return int(self.data.batch_size[0])

    def sample(self, batch_size: int | None = None) -> TensorDict:
        n = self.batch_size if batch_size is None else int(batch_size)
        return self.data[torch.randint(0, len(self), (n,), generator=self.generator)]


class MixedSampler:
    """Each batch holds ``round(share_i * batch_size)`` rows from source ``i`` (largest source fills the
    rounding rest); fields missing from a source are dropped, except the flags in ``DEFAULT_TRUE``."""

    DEFAULT_TRUE = ("has_waypoints", "hv_valid")

    def __init__(self, sources: Sequence, shares: Sequence[float], batch_size: int) -> None:
        if len(sources) != len(shares) or not sources:
            raise ValueError("need one share per source")
        self.sources, self.counts, self.batch_size = list(sources), self.split(batch_size, shares), batch_size

    @staticmethod
    def split(batch_size: int, shares: Sequence[float]) -> list[int]:
        """Rows per source in each batch (build a replay buffer with its count as its batch size)."""
        shares = [float(s) for s in shares]
        if any(s < 0 for s in shares) or not np.isclose(sum(shares), 1.0):
            raise ValueError(f"shares must be >= 0 and sum to 1, got {shares}")
        counts = [int(round(s * batch_size)) for s in shares]
        counts[int(np.argmax(shares))] += batch_size - sum(counts)
        return counts

    def sample(self) -> TensorDict:
        parts = [
            src.sample() if getattr(src, "batch_size", None) == n else src.sample(n)
            for src, n in zip(self.sources, self.counts)
            if n > 0
        ]
        for flag in self.DEFAULT_TRUE:  # a flag one source carries is True for the sources without it
            if any(flag in p.keys() for p in parts):
                for p in parts:
                    if flag not in p.keys():
                        p.set(flag, torch.ones(p.batch_size[0], dtype=torch.bool))
        keys = sorted(set.intersection(*(set(p.keys()) for p in parts)))
        parts = [p.select(*keys) for p in parts]
        if "waypoints" in keys:  # sources may store different numbers of point slots: zero-pad
            width = max(p["waypoints"].shape[1] for p in parts)
            for p in parts:
                w = p["waypoints"]
                if w.shape[1] < width:
                    p.set("waypoints", torch.cat([w, w.new_zeros(w.shape[0], width - w.shape[1], 2)], 1))
        return torch.cat(parts, 0)


def _task_index(instruction: str, instructions: list[str]) -> int:
    if instruction not in instructions:
        instructions.append(instruction)
    return instructions.index(instruction)


def _long_column(cols: dict, key: str, n: int, default: int = 0) -> torch.Tensor:
    if key not in cols:
        return torch.full((n,), default, dtype=torch.long)
    return torch.as_tensor(np.asarray(cols[key]).reshape(n), dtype=torch.long)


def lerobot_frames(root: str | Path, *, chunk_size: int, image_size: int, instructions: list[str]) -> TensorDict:
    """Every frame of a LeRobot v3 dataset (our export or a real-robot recording) as training rows.

    ``instructions`` is extended in place with tasks it does not yet hold, so ``task_index`` stays a
    valid index into it. Columns the recording lacks (h^v labels, waypoints) default to "no prompt".
    """
    from topovla_ms.data.export_lerobot import read_lerobot
    from topovla_ms.data.loader import action_chunks, resize_images

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    _, episodes = read_lerobot(root)
    if not episodes:
        raise ValueError(f"{root} holds no episodes")
    rows = []
    for ep in episodes:
        cols = ep.columns
        for key in ("observation.state", "action"):
            if key not in cols:
                raise ValueError(f"{root}: episode {ep.index} has no {key!r} column")
        state = torch.as_tensor(np.stack(cols["observation.state"]), dtype=torch.float32)
        actions = torch.as_tensor(np.stack(cols["action"]), dtype=torch.float32)
        T = actions.shape[0]
        chunk, pad = action_chunks(actions, chunk_size)
        if "waypoints" in cols:
            wp = torch.as_tensor(np.stack(cols["waypoints"]), dtype=torch.float32).reshape(T, -1, 2)
        else:
            wp = torch.zeros(T, 0, 2)
        rows.append(
            TensorDict(
                rgb=resize_images(torch.from_numpy(ep.frames), (image_size, image_size)),
                state=state,
                action_chunk=chunk,
                action_is_pad=pad,
                task_index=torch.full((T,), _task_index(ep.task, instructions), dtype=torch.long),
                hv=_long_column(cols, "hv", T),
                h_star=_long_column(cols, "h_star", T),
                waypoints=wp,
                waypoints_len=_long_column(cols, "waypoints_len", T),
                prompt_kind=_long_column(cols, "prompt_kind", T),
                batch_size=[T],
            )
        )
    widths = {r["waypoints"].shape[1] for r in rows}
    if len(widths) > 1:
        raise ValueError(f"{root}: episodes disagree on the number of waypoint slots {sorted(widths)}")
    return torch.cat(rows, 0)


def load_hv_labels(
    folder: str | Path,
    labels: str | Path,
    *,
    image_size: int,
    instructions: list[str],
    hv_values: Sequence[int],
    default_instruction: str | None = None,
    default_h_star: int | None = None,
) -> TensorDict:
    """Human-labelled real images -> h^v-only training rows (``has_waypoints = False``).

    ``labels`` is a CSV (header ``image,hv[,instruction][,h_star]``) or a JSONL file with those keys;
    ``image`` is a path relative to ``folder``. Every problem names the file and row.
    """
    import cv2

    from topovla_ms.data.loader import resize_images

    folder, labels = Path(folder), Path(labels)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder does not exist: {folder}")
    if not labels.is_file():
        raise FileNotFoundError(f"label file does not exist: {labels}")
    if labels.suffix.lower() == ".csv":
        with labels.open(newline="") as f:
            entries = list(csv.DictReader(f))
    elif labels.suffix.lower() in (".jsonl", ".json"):
        entries = []
        for n, line in enumerate(labels.read_text().splitlines(), 1):
            if line.strip():
                try:
                    entries.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise ValueError(f"{labels}:{n}: not JSON ({e})") from e
    else:
        raise ValueError(f"{labels}: label file must be .csv or .jsonl")
    if not entries:
        raise ValueError(f"{labels} holds no labels")
    allowed = {int(v) for v in hv_values}
    images, hv, h_star, task = [], [], [], []
    for n, e in enumerate(entries, 1):
        where = f"{labels} row {n}"
        if "image" not in e or "hv" not in e:
            raise ValueError(f"{where}: needs 'image' and 'hv' fields, got {sorted(e)}")
        try:
            value = int(str(e["hv"]).strip())
        except ValueError:
            raise ValueError(f"{where}: hv {e['hv']!r} is not an integer") from None
        if value not in allowed:
            raise ValueError(f"{where}: hv {value} is not one of {sorted(allowed)}")
        path = folder / str(e["image"])
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{where}: cannot read image {path}")
        rgb = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        images.append(resize_images(rgb[None], (image_size, image_size))[0])
        instruction = e.get("instruction") or default_instruction
        if not instruction:
            raise ValueError(f"{where}: no instruction (give a column or default_instruction)")
        hs = e.get("h_star", default_h_star)
        if hs in (None, ""):
            raise ValueError(f"{where}: no h_star (give a column or default_h_star)")
        hv.append(value)
        h_star.append(int(hs))
        task.append(_task_index(str(instruction), instructions))
    return _hv_rows(torch.stack(images), task, hv, h_star, [True] * len(images))


def load_hv_frames(
    dirs: Sequence[str | Path], *, image_size: int, instructions: list[str], hv_values: Sequence[int]
) -> TensorDict:
    """Every observation of simulator-labelled dataset folders (e.g. ``topovla_ms.vlm_eval``'s sampled
    configurations) -> h^v-only training rows, like :func:`load_hv_labels` but labelled by the simulator.

    Why: D_train's h^v != h* frames come from a handful of Algorithm-1 instances, so the h^v call sees
    only a few distinct mismatched configurations; resets and oracle states of many random
    configurations are cheap and carry exact labels. Their waypoints are unknown (no correction was
    planned there), so they supervise the h^v call only. Frames whose h^v is invalid or outside
    ``hv_values`` are left out.
    """
    from topovla_ms.data.loader import iter_frames

    allowed = {int(v) for v in hv_values}
    images, hv, h_star, task, valid = [], [], [], [], []
    for f in iter_frames(list(dirs), success_only=False, image_size=(image_size, image_size)):
        if f.hv_valid and f.hv in allowed:
            images.append(torch.from_numpy(f.image))
            hv.append(f.hv)
            h_star.append(f.h_star)
            task.append(_task_index(f.instruction, instructions))
            valid.append(True)
    if not images:
        raise ValueError(f"no usable h^v frames (valid, h^v in {sorted(allowed)}) in {[str(d) for d in dirs]}")
    return _hv_rows(torch.stack(images), task, hv, h_star, valid)


def _hv_rows(rgb: torch.Tensor, task: list[int], hv: list[int], h_star: list[int], valid: list[bool]) -> TensorDict:
    """h^v-only rows: the waypoint call's loss is masked (``has_waypoints = False``)."""
    n = rgb.shape[0]
    return TensorDict(
        rgb=rgb,
        task_index=torch.tensor(task),
        hv=torch.tensor(hv),
        h_star=torch.tensor(h_star),
        waypoints=torch.zeros(n, 1, 2),
        waypoints_len=torch.zeros(n, dtype=torch.long),
        prompt_kind=torch.zeros(n, dtype=torch.long),
        has_waypoints=torch.zeros(n, dtype=torch.bool),
        hv_valid=torch.tensor(valid, dtype=torch.bool),
        batch_size=[n],
    )
