"""Episodes on disk: ManiSkill's trajectory format (one `.h5` + `.json` pair per episode) plus our fields.

Each episode file holds a single `traj_0` group laid out as `mani_skill.utils.wrappers.RecordEpisode`
writes it (`actions`, `terminated`, `truncated`, `success`, `env_states`, `obs/...`), so
`python -m mani_skill.trajectory.replay_trajectory --traj-path ep_000000.h5 --use-env-states -o rgb`
re-renders it in any observation mode. Beside those live the per-step fields the method needs
(`extras/hv`, `extras/waypoints`, ...; see docs/CONTRACTS.md, "Episodes on disk"). Images are stored raw:
prompts are drawn when a dataset is read, so one recording serves prompted and unprompted training.

A dataset folder holds the pairs and `manifest.json`, the list of finished episodes (failed ones too,
without files, so that they are counted and a resumed run does not redo them). Every file is written to a
temporary name and `os.replace`d, so a killed process never leaves a half-written file under a final name.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from topovla_ms.prompts import PromptKind

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SOURCES = ("nominal", "correction", "continuation")
# extras/prompt_kind codes: topovla_ms.prompts.PromptKind's values (the one enum), by lower-case name
PROMPT_NONE, PROMPT_CORRECTION, PROMPT_CONTINUATION = (
    int(PromptKind.NONE),
    int(PromptKind.CORRECTION),
    int(PromptKind.CONTINUATION),
)
PROMPT_KINDS = {k.name.lower(): int(k) for k in PromptKind}
TMP_SUFFIX = ".tmp"
LOCK_FILE = ".manifest.lock"

# per-observation fields under `extras/` (name -> dtype); `obs/rgb` and `obs/state` are separate
_EXTRAS = {
    "hv": np.int64,
    "hv_value": np.float64,
    "hv_valid": np.bool_,
    "ee_pose": np.float32,
    "subgoal": np.int64,
    "waypoints": np.float32,
    "waypoints_len": np.int64,
    "prompt_kind": np.int64,
}


class CorruptEpisodeError(ValueError):
    """An episode file that is missing, truncated or does not match the format; the message names it."""


@dataclass
class Episode:
    """One recorded episode with `T` actions and `T + 1` observations (numpy arrays, CPU).

    Per-transition arrays have length T, per-observation arrays length T + 1. `env_states` is the nested
    dict `env.get_state_dict()` returns with a leading time axis (T + 1), or None when not recorded.
    """

    actions: np.ndarray  # float32 [T, A]
    rgb: np.ndarray  # uint8 [T+1, H, W, 3]
    state: np.ndarray  # float32 [T+1, S]
    hv: np.ndarray  # int64 [T+1]
    hv_value: np.ndarray  # float64 [T+1]
    ee_pose: np.ndarray  # float32 [T+1, 2, 7]
    subgoal: np.ndarray  # int64 [T+1]
    camera_intrinsic: np.ndarray  # float64 [3, 3]
    camera_extrinsic: np.ndarray  # float64 [3, 4]
    task: str
    instruction: str
    h_star: int
    source: str = "nominal"
    terminated: np.ndarray | None = None  # bool [T]; default all False but the last = success
    truncated: np.ndarray | None = None  # bool [T]
    success: np.ndarray | None = None  # bool [T]
    hv_valid: np.ndarray | None = None  # bool [T+1]; default all True
    waypoints: np.ndarray | None = None  # float32 [T+1, P, 2]; default P = 0
    waypoints_len: np.ndarray | None = None  # int64 [T+1]
    prompt_kind: np.ndarray | None = None  # int64 [T+1]
    env_states: dict | None = None
    rewards: np.ndarray | None = None  # float32 [T]
    # ManiSkill metadata: what replay_trajectory needs to rebuild the env and its reset
    env_id: str = ""
    env_kwargs: dict = field(default_factory=dict)
    max_episode_steps: int | None = None
    control_mode: str | dict = "pd_ee_delta_pose"  # multi-agent envs: {agent uid: mode}
    seed: int | None = None
    reset_kwargs: dict = field(default_factory=dict)
    subgoal_names: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)  # free-form JSON-able extras (e.g. the parent episode)
    # float32 [T+1, K, 3] world points on the moved objects (env.peek_object_points()), for PEEK's labels;
    # None when the env does not expose them
    object_points: np.ndarray | None = None

    def __post_init__(self) -> None:
        T = int(np.asarray(self.actions).shape[0]) if np.ndim(self.actions) == 2 else -1
        n = T + 1
        if self.terminated is None:
            self.terminated = np.zeros(T, bool) if T >= 0 else None
        if self.truncated is None:
            self.truncated = np.zeros(T, bool) if T >= 0 else None
        if self.success is None:
            self.success = np.zeros(T, bool) if T >= 0 else None
        if self.hv_valid is None:
            self.hv_valid = np.ones(n, bool) if T >= 0 else None
        if self.waypoints is None:
            self.waypoints = np.zeros((n, 0, 2), np.float32) if T >= 0 else None
        if self.waypoints_len is None:
            self.waypoints_len = np.zeros(n, np.int64) if T >= 0 else None
        if self.prompt_kind is None:
            self.prompt_kind = np.zeros(n, np.int64) if T >= 0 else None
        self.validate()

    @property
    def length(self) -> int:
        """Number of transitions T."""
        return int(self.actions.shape[0])

    @property
    def is_success(self) -> bool:
        return bool(self.length > 0 and self.success[-1])

    def validate(self) -> None:
        """Check shapes, dtypes and values; raises ValueError naming the first bad field."""
        a = np.asarray(self.actions)
        if a.ndim != 2:
            raise ValueError(f"actions must be [T, A], got shape {a.shape}")
        T = a.shape[0]
        if T < 1:
            raise ValueError("an episode needs at least one action")
        self.actions = a.astype(np.float32, copy=False)
        if not np.isfinite(self.actions).all():
            raise ValueError("actions contain NaN or inf")

        def arr(name: str, dtype, shape_tail: tuple | None, length: int) -> np.ndarray:
            x = np.asarray(getattr(self, name))
            if x.ndim == 0 or x.shape[0] != length:
                raise ValueError(f"{name} must have {length} entries along axis 0, got shape {x.shape}")
            if shape_tail is not None and tuple(x.shape[1:]) != shape_tail:
                raise ValueError(f"{name} must be [{length}, {', '.join(map(str, shape_tail))}], got {x.shape}")
            if np.issubdtype(dtype, np.integer) and not np.issubdtype(x.dtype, np.integer):
                if np.issubdtype(x.dtype, np.floating) and np.isfinite(x).all() and (x == np.round(x)).all():
                    pass
                elif x.dtype != np.bool_:
                    raise ValueError(f"{name} must be integer, got {x.dtype}")
            x = x.astype(dtype, copy=False)
            if np.issubdtype(x.dtype, np.floating) and not np.isfinite(x).all():
                raise ValueError(f"{name} contains NaN or inf")
            setattr(self, name, x)
            return x

        for name in ("terminated", "truncated", "success"):
            arr(name, np.bool_, (), T)
        rgb = np.asarray(self.rgb)
        if rgb.ndim != 4 or rgb.shape[0] != T + 1 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be [T+1={T + 1}, H, W, 3], got {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
        self.rgb = rgb
        arr("state", np.float32, None, T + 1)
        if self.state.ndim != 2:
            raise ValueError(f"state must be [T+1, S], got {self.state.shape}")
        arr("hv", np.int64, (), T + 1)
        arr("hv_value", np.float64, (), T + 1)
        arr("hv_valid", np.bool_, (), T + 1)
        arr("ee_pose", np.float32, (2, 7), T + 1)
        arr("subgoal", np.int64, (), T + 1)
        wp = arr("waypoints", np.float32, None, T + 1)
        if wp.ndim != 3 or wp.shape[2] != 2:
            raise ValueError(f"waypoints must be [T+1, P, 2], got {wp.shape}")
        wl = arr("waypoints_len", np.int64, (), T + 1)
        if (wl < 0).any() or (wl > wp.shape[1]).any():
            raise ValueError(f"waypoints_len must lie in [0, P={wp.shape[1]}], got {wl.min()}..{wl.max()}")
        pk = arr("prompt_kind", np.int64, (), T + 1)
        if not np.isin(pk, list(PROMPT_KINDS.values())).all():
            raise ValueError(f"prompt_kind must be 0 (none), 1 (correction) or 2 (continuation), got {np.unique(pk)}")
        if ((wl > 0) & (pk == PROMPT_NONE)).any():
            raise ValueError("steps with waypoints need prompt_kind 1 or 2")
        if self.rewards is not None:
            arr("rewards", np.float32, (), T)
        if self.object_points is not None:
            op = arr("object_points", np.float32, None, T + 1)
            if op.ndim != 3 or op.shape[2] != 3:
                raise ValueError(f"object_points must be [T+1, K, 3], got {op.shape}")
        ci = np.asarray(self.camera_intrinsic, dtype=np.float64)
        ce = np.asarray(self.camera_extrinsic, dtype=np.float64)
        if ci.shape != (3, 3) or ce.shape != (3, 4):
            raise ValueError(f"camera_intrinsic must be [3, 3] and camera_extrinsic [3, 4], got {ci.shape}, {ce.shape}")
        if not (np.isfinite(ci).all() and np.isfinite(ce).all()):
            raise ValueError("camera parameters contain NaN or inf")
        self.camera_intrinsic, self.camera_extrinsic = ci, ce
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {self.source!r}")
        self.h_star = int(self.h_star)
        if self.env_states is not None:
            for key, leaf in _iter_leaves(self.env_states):
                if np.asarray(leaf).shape[:1] != (T + 1,):
                    raise ValueError(f"env_states/{key} must have T+1={T + 1} entries, got {np.asarray(leaf).shape}")


def _iter_leaves(tree: Mapping, prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            yield from _iter_leaves(v, key + "/")
        else:
            yield key, v


def _jsonable(x: Any) -> Any:
    """numpy / torch scalars and arrays -> plain JSON types (for env kwargs, reset kwargs, info)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Write JSON to `path` through a temporary file and `os.replace` (readers see old or new, never half)."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    _fsync_write(tmp, (json.dumps(_jsonable(obj), indent=2) + "\n").encode())
    os.replace(tmp, path)


def episode_json(ep: Episode) -> dict:
    """The ManiSkill trajectory JSON (env_info + one episode) with our metadata under `topovla`."""
    seed = None if ep.seed is None else int(ep.seed)
    reset_kwargs = dict(_jsonable(ep.reset_kwargs))
    if seed is not None:
        reset_kwargs.setdefault("seed", seed)
    episode = {
        "episode_id": 0,
        "episode_seed": seed,
        "reset_kwargs": reset_kwargs,
        "control_mode": ep.control_mode,
        "elapsed_steps": ep.length,
        "success": ep.is_success,
        "info": _jsonable(ep.info),
    }
    return {
        "env_info": {
            "env_id": ep.env_id,
            "env_kwargs": _jsonable(ep.env_kwargs),
            "max_episode_steps": ep.max_episode_steps,
        },
        "source_type": ep.source,
        "source_desc": "topovla-ms: scripted-oracle and Algorithm 1 demonstrations",
        "episodes": [episode],
        "topovla": {
            "format_version": FORMAT_VERSION,
            "task": ep.task,
            "instruction": ep.instruction,
            "h_star": ep.h_star,
            "source": ep.source,
            "subgoal_names": list(ep.subgoal_names),
        },
    }


def _write_tree(group: h5py.Group, tree: Mapping) -> None:
    for k, v in tree.items():
        if isinstance(v, Mapping):
            _write_tree(group.create_group(str(k), track_order=True), v)
        else:
            group.create_dataset(str(k), data=np.asarray(v))


def write_episode(directory: str | Path, name: str, ep: Episode, *, compression_level: int = 4) -> Path:
    """Write `name.h5` + `name.json` into `directory` atomically; returns the `.h5` path.

    The `.h5` is replaced into place before the `.json`, and a reader requires both, so a crash between
    the two renames leaves an episode that `read_episode` reports as incomplete instead of half-read.
    """
    ep.validate()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    h5_path, json_path = directory / f"{name}.h5", directory / f"{name}.json"
    tmp_h5 = directory / f"{name}.h5{TMP_SUFFIX}"
    T = ep.length
    H, W = ep.rgb.shape[1:3]
    with h5py.File(tmp_h5, "w", track_order=True) as f:
        f.attrs["topovla_format_version"] = FORMAT_VERSION
        g = f.create_group("traj_0", track_order=True)
        g.create_dataset("actions", data=ep.actions, dtype=np.float32)
        g.create_dataset("terminated", data=ep.terminated, dtype=bool)
        g.create_dataset("truncated", data=ep.truncated, dtype=bool)
        g.create_dataset("success", data=ep.success, dtype=bool)
        if ep.rewards is not None:
            g.create_dataset("rewards", data=ep.rewards, dtype=np.float32)
        if ep.env_states is not None:
            _write_tree(g.create_group("env_states", track_order=True), ep.env_states)
        obs = g.create_group("obs", track_order=True)
        obs.create_dataset(
            "rgb",
            data=ep.rgb,
            dtype=np.uint8,
            chunks=(1, H, W, 3),
            compression="gzip",
            compression_opts=compression_level,
        )
        obs.create_dataset("state", data=ep.state, dtype=np.float32)
        ex = g.create_group("extras", track_order=True)
        for key, dtype in _EXTRAS.items():
            ex.create_dataset(key, data=getattr(ep, key), dtype=dtype)
        if ep.object_points is not None:
            ex.create_dataset("object_points", data=ep.object_points, dtype=np.float32)
        g.attrs["camera_intrinsic"] = ep.camera_intrinsic
        g.attrs["camera_extrinsic"] = ep.camera_extrinsic
        g.attrs["source"] = ep.source
        g.attrs["instruction"] = ep.instruction
        g.attrs["task"] = ep.task
        g.attrs["h_star"] = ep.h_star
        g.attrs["length"] = T
        f.flush()
    with open(tmp_h5, "rb+") as fh:
        os.fsync(fh.fileno())
    tmp_json = directory / f"{name}.json{TMP_SUFFIX}"
    _fsync_write(tmp_json, (json.dumps(episode_json(ep), indent=2) + "\n").encode())
    os.replace(tmp_h5, h5_path)
    os.replace(tmp_json, json_path)
    return h5_path


def _read_tree(group: h5py.Group) -> dict:
    return {k: (_read_tree(v) if isinstance(v, h5py.Group) else v[()]) for k, v in group.items()}


def _attr_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def read_episode(path: str | Path, *, load_rgb: bool = True, load_env_states: bool = True) -> Episode:
    """Read an episode from its `.h5` path (the `.json` beside it is required too).

    Raises FileNotFoundError for a missing file and CorruptEpisodeError (naming the file and the field)
    for a truncated, incomplete or malformed one. With `load_rgb=False` the images are replaced by a
    zero-size placeholder `[T+1, 0, 0, 3]` (for metadata scans).
    """
    path = Path(path)
    if path.suffix != ".h5":
        path = path.with_suffix(".h5")
    json_path = path.with_suffix(".json")
    if not path.is_file():
        raise FileNotFoundError(f"episode file not found: {path}")
    if not json_path.is_file():
        raise CorruptEpisodeError(f"{path}: incomplete episode, {json_path.name} is missing")
    try:
        meta = json.loads(json_path.read_text())
        ep_meta = meta["episodes"][0]
        env_info = meta["env_info"]
        ours = meta["topovla"]
    except (json.JSONDecodeError, KeyError, IndexError, TypeError) as e:
        raise CorruptEpisodeError(f"{json_path}: malformed trajectory JSON ({type(e).__name__}: {e})") from None
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise CorruptEpisodeError(f"{path}: not a readable HDF5 file, probably truncated ({e})") from None
    try:
        with f:
            if "traj_0" not in f:
                raise CorruptEpisodeError(f"{path}: no traj_0 group")
            g = f["traj_0"]
            try:
                actions = g["actions"][()]
                T = actions.shape[0]
                rgb = g["obs/rgb"][()] if load_rgb else np.zeros((T + 1, 0, 0, 3), np.uint8)
                fields = dict(
                    actions=actions,
                    terminated=g["terminated"][()],
                    truncated=g["truncated"][()],
                    success=g["success"][()],
                    rewards=g["rewards"][()] if "rewards" in g else None,
                    env_states=_read_tree(g["env_states"]) if (load_env_states and "env_states" in g) else None,
                    rgb=rgb,
                    state=g["obs/state"][()],
                    **{k: g[f"extras/{k}"][()] for k in _EXTRAS},
                    object_points=g["extras/object_points"][()] if "extras/object_points" in g else None,
                    camera_intrinsic=np.asarray(g.attrs["camera_intrinsic"]),
                    camera_extrinsic=np.asarray(g.attrs["camera_extrinsic"]),
                    source=_attr_str(g.attrs["source"]),
                    instruction=_attr_str(g.attrs["instruction"]),
                    task=_attr_str(g.attrs["task"]),
                    h_star=int(g.attrs["h_star"]),
                )
            except KeyError as e:
                raise CorruptEpisodeError(f"{path}: missing field ({e})") from None
            except OSError as e:
                raise CorruptEpisodeError(f"{path}: unreadable data, probably truncated ({e})") from None
    except OSError as e:
        raise CorruptEpisodeError(f"{path}: unreadable HDF5 file ({e})") from None
    if int(ep_meta.get("elapsed_steps", -1)) != fields["actions"].shape[0]:
        raise CorruptEpisodeError(
            f"{path}: {json_path.name} says {ep_meta.get('elapsed_steps')} steps, "
            f"the .h5 has {fields['actions'].shape[0]}"
        )
    try:
        return Episode(
            **fields,
            env_id=env_info.get("env_id", ""),
            env_kwargs=env_info.get("env_kwargs") or {},
            max_episode_steps=env_info.get("max_episode_steps"),
            control_mode=ep_meta.get("control_mode", ""),
            seed=ep_meta.get("episode_seed"),
            reset_kwargs=ep_meta.get("reset_kwargs") or {},
            subgoal_names=list(ours.get("subgoal_names", [])),
            info=ep_meta.get("info") or {},
        )
    except ValueError as e:
        raise CorruptEpisodeError(f"{path}: {e}") from None


def episode_name(index: int) -> str:
    return f"ep_{index:06d}"


@dataclass
class EpisodeRecord:
    """One manifest line: a finished episode, successful or not (failed ones have no file)."""

    index: int
    seed: int | None
    success: bool
    length: int
    source: str
    task: str
    file: str | None  # "ep_000003.h5" relative to the dataset folder, or None when not stored
    seconds: float = 0.0
    info: dict = field(default_factory=dict)


@contextlib.contextmanager
def _manifest_lock(root: Path) -> Iterator[None]:
    """Exclusive advisory lock on a dataset folder while files and the manifest change.

    Held only for one episode's write, so two writers on the same folder (say, a resumed run started
    while the first still runs) serialize and see each other's episodes instead of overwriting the
    manifest. `flock` locks vanish with their process, so a killed writer never leaves the folder locked.
    """
    root.mkdir(parents=True, exist_ok=True)
    with open(root / LOCK_FILE, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class DatasetWriter:
    """Appends episodes to a dataset folder and keeps `manifest.json` current (crash-safe, resumable).

    `config` is a JSON-able description of what produced the data; reopening a folder with `resume=True`
    requires the same config, so a resumed run cannot silently mix two settings.
    """

    def __init__(self, root: str | Path, config: Mapping[str, Any] | None = None, *, resume: bool = False):
        self.root = Path(root)
        self.config = _jsonable(dict(config or {}))
        self.records: dict[int, EpisodeRecord] = {}
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"dataset folder {self.root} exists and is not a folder")
        # resume: listed episodes whose files failed the check (they are redone) -> (record, what is wrong)
        self.redone: dict[int, tuple[EpisodeRecord, str]] = {}
        with _manifest_lock(self.root):
            if (self.root / MANIFEST).exists():
                if not resume:
                    raise ValueError(
                        f"{self.root} already holds a dataset ({MANIFEST}); pass --resume or use a new folder"
                    )
                self._merge_from_disk(verify=True)
            elif any(self.root.glob("ep_*.h5")):
                raise ValueError(f"{self.root} holds episode files but no {MANIFEST}; refusing to mix datasets")
            for stale in self.root.glob(f"*{TMP_SUFFIX}"):  # left by a killed writer (none is mid-write: locked)
                stale.unlink()
            self._save()

    def _merge_from_disk(self, *, verify: bool = False) -> None:
        manifest = self.root / MANIFEST
        if not manifest.exists():
            return
        data = _load_manifest(manifest)
        if data.get("config", {}) != self.config:
            raise ValueError(
                f"{manifest}: cannot resume, the dataset was written with a different config:\n"
                f"  on disk: {json.dumps(data.get('config'), sort_keys=True)}\n"
                f"  now:     {json.dumps(self.config, sort_keys=True)}"
            )
        for r in data["episodes"]:
            try:
                rec = EpisodeRecord(**r)
            except TypeError as e:
                raise CorruptEpisodeError(f"{manifest}: malformed episode entry ({e})") from None
            if rec.index in self.records:
                continue
            if rec.file is not None and not (self.root / rec.file).is_file():
                continue  # listed but lost: it will be redone
            if verify and rec.file is not None:  # resume trusts no file it has not opened
                problem = verify_episode(self.root / rec.file, rec.length)
                if problem is not None:
                    self.redone[rec.index] = (rec, problem)
                    continue  # torn or truncated: it will be redone
            self.records[rec.index] = rec

    @property
    def done_indices(self) -> set[int]:
        return set(self.records)

    def next_index(self) -> int:
        return max(self.records, default=-1) + 1

    def add(
        self,
        ep: Episode | None,
        *,
        index: int | None = None,
        store: bool = True,
        seconds: float = 0.0,
        record: EpisodeRecord | None = None,
    ) -> EpisodeRecord:
        """Record episode `index` (default: the next free one); write its files when `store`."""
        if record is None and ep is None:
            raise ValueError("need an episode or a record")
        if store and ep is None:
            raise ValueError("store=True needs an episode")
        with _manifest_lock(self.root):
            self._merge_from_disk()  # episodes another writer added meanwhile
            index = self.next_index() if index is None else int(index)
            if index in self.records:
                raise ValueError(f"episode {index} is already in {self.root / MANIFEST}")
            if record is None:
                record = EpisodeRecord(
                    index=index,
                    seed=ep.seed,
                    success=ep.is_success,
                    length=ep.length,
                    source=ep.source,
                    task=ep.task,
                    file=None,
                    seconds=float(seconds),
                )
            record.index = index
            if store:
                h5 = write_episode(self.root, episode_name(index), ep)
                record.file = h5.name
            self.records[index] = record
            self._save()
        return record

    def discard(self, indices) -> None:
        """Drop episodes from the manifest, then delete their files (work a resumed run redoes)."""
        indices = sorted(set(int(i) for i in indices))
        if not indices:
            return
        with _manifest_lock(self.root):
            self._merge_from_disk()
            dropped = [self.records.pop(i) for i in indices if i in self.records]
            self._save()
            for rec in dropped:
                if rec.file is not None:
                    (self.root / rec.file).unlink(missing_ok=True)
                    (self.root / rec.file).with_suffix(".json").unlink(missing_ok=True)

    def _save(self) -> None:
        atomic_write_json(
            self.root / MANIFEST,
            {
                "format_version": FORMAT_VERSION,
                "config": self.config,
                "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "episodes": [vars(self.records[i]) for i in sorted(self.records)],
            },
        )


def verify_episode(path: str | Path, length: int | None = None) -> str | None:
    """Cheap check of a stored episode: both files open, the arrays are complete and `length` (the
    manifest's) matches. None when fine, else what is wrong."""
    try:
        ep = read_episode(path, load_rgb=False, load_env_states=False)
        with h5py.File(path, "r") as f:
            rgb = f["traj_0/obs/rgb"]
            if rgb.shape[0] != ep.length + 1:
                return f"{rgb.shape[0]} images for {ep.length} actions"
            rgb[-1]  # the last chunk decompresses: the data is all there
    except (OSError, ValueError, KeyError) as e:
        return f"{type(e).__name__}: {e}"
    if length is not None and ep.length != length:
        return f"{ep.length} actions on disk, {length} in the manifest"
    return None


def _load_manifest(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        if not isinstance(data.get("episodes"), list):
            raise KeyError("episodes")
        return data
    except (json.JSONDecodeError, KeyError, AttributeError) as e:
        raise CorruptEpisodeError(f"{path}: malformed manifest ({type(e).__name__}: {e})") from None


class Dataset:
    """Read side of a dataset folder: the manifest plus lazy access to the episode files."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise FileNotFoundError(f"not a dataset folder (no {MANIFEST}): {self.root}")
        data = _load_manifest(path)
        self.config: dict = data.get("config", {})
        try:
            self.records = [EpisodeRecord(**r) for r in data["episodes"]]
        except TypeError as e:
            raise CorruptEpisodeError(f"{path}: malformed episode entry ({e})") from None

    def stored(self, *, success_only: bool = True, sources: tuple[str, ...] | None = None) -> list[EpisodeRecord]:
        """Records with files on disk, optionally only successful ones and only the given sources."""
        out = []
        for r in self.records:
            if r.file is None or (success_only and not r.success):
                continue
            if sources is not None and r.source not in sources:
                continue
            out.append(r)
        return out

    def path(self, record: EpisodeRecord) -> Path:
        if record.file is None:
            raise ValueError(f"episode {record.index} has no stored file")
        return self.root / record.file

    def read(self, record: EpisodeRecord, **kwargs) -> Episode:
        return read_episode(self.path(record), **kwargs)

    def __iter__(self) -> Iterator[Episode]:
        for r in self.stored():
            yield self.read(r)

    def __len__(self) -> int:
        return len(self.stored())

    def summary(self) -> dict:
        n = len(self.records)
        ok = sum(r.success for r in self.records)
        lengths = [r.length for r in self.records if r.success]
        return {
            "episodes": n,
            "successful": ok,
            "stored": len(self.stored(success_only=False)),
            "mean_length": float(np.mean(lengths)) if lengths else 0.0,
        }
