"""Export a dataset folder to a LeRobotDataset (parquet + mp4), written with pyarrow and PyAV.

Two versions, `LeRobotExportConfig.version`:
- **v3.0** (default): what current LeRobot releases (>= 0.4, incl. their pi0 / pi0.5 training) read
  natively; LeRobot converts v2.1 -> v3.0 but not back, so v3.0 is the one a current LeRobot fine-tune
  consumes as is. Many episodes per file (`episodes_per_file`), episodes located through
  `meta/episodes/*.parquet`:
  `meta/{info.json, stats.json, tasks.parquet, episodes/chunk-000/file-000.parquet}`,
  `data/chunk-000/file-000.parquet`, `videos/observation.images.scene/chunk-000/file-000.mp4`.
- **v2.1**: what openpi's loader reads (it pins a pre-v3 LeRobot): one parquet and one mp4 per episode,
  `meta/{info.json, episodes.jsonl, episodes_stats.jsonl, tasks.jsonl, stats.json}`.

LeRobot itself needs Python >= 3.12, so the files are written here directly and verified by reading them
back (`read_lerobot`); with `scripts/setup_lerobot.sh`'s venv the tests also load v3.0 exports with
`lerobot.datasets.LeRobotDataset` and convert v2.1 exports with LeRobot's official v2.1 -> v3.0 script.

Each LeRobot frame is observation `t` with action `t` (the final observation, which has no action, is
dropped). Images are the (optionally prompted) scene-camera frames the VLA trains on. The method's labels
travel as non-observation columns (`hv`, `h_star`, `waypoints`, `waypoints_len`, `prompt_kind`,
`subgoal`) so that LeRobot policies, which treat every `observation.*` key as an input, do not see them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from topovla_ms.data.format import SOURCES, Dataset, Episode, EpisodeRecord

CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH_V21 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH_V21 = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
VERSIONS = ("v3.0", "v2.1")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's q01..q99 (pi0.5 normalizes with q01/q99)

STATE_NAMES = (
    [f"left_q{i}" for i in range(7)]
    + ["left_finger0", "left_finger1"]
    + [f"right_q{i}" for i in range(7)]
    + ["right_finger0", "right_finger1"]
    + [f"left_tcp_{k}" for k in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    + [f"right_tcp_{k}" for k in ("x", "y", "z", "qw", "qx", "qy", "qz")]
)
ACTION_NAMES = [f"{arm}_{k}" for arm in ("left", "right") for k in ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")]


@dataclass
class LeRobotExportConfig:
    """How a dataset folder becomes a LeRobot v3.0 dataset."""

    version: str = "v3.0"  # "v3.0" (LeRobot >= 0.4) or "v2.1" (openpi's pinned LeRobot)
    fps: int = 20  # the tasks' control frequency (20 Hz)
    image_key: str = "observation.images.scene"
    image_size: tuple[int, int] | None = (224, 224)  # (H, W); None keeps the recorded size (must be even)
    draw_prompts: bool = True  # draw waypoint prompts into the frames (what the VLA trains on)
    vcodec: str = "libx264"  # decodable by PyAV/torchcodec everywhere; LeRobot's own default is libsvtav1
    crf: int = 18
    gop: int = 2  # keyframe interval: LeRobot decodes random frames, short GOPs keep seeks cheap
    episodes_per_file: int = 100
    max_waypoints: int = 16
    robot_type: str = "bimanual_panda"
    success_only: bool = True
    sources: tuple[str, ...] | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.version not in VERSIONS:
            raise ValueError(f"version must be one of {VERSIONS}, got {self.version!r}")
        if self.fps <= 0 or self.episodes_per_file < 1:
            raise ValueError("fps and episodes_per_file must be positive")
        if self.sources is not None and set(self.sources) - set(SOURCES):
            raise ValueError(f"unknown sources {sorted(set(self.sources) - set(SOURCES))}; valid: {SOURCES}")


def _features(H: int, W: int, S: int, A: int, P: int, cfg: LeRobotExportConfig) -> dict:
    scalar = lambda dt: {"dtype": dt, "shape": [1], "names": None}
    return {
        cfg.image_key: {
            "dtype": "video",
            "shape": [H, W, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": H,
                "video.width": W,
                "video.codec": cfg.vcodec.replace("lib", "").replace("x264", "h264"),
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": cfg.fps,
                "video.channels": 3,
                "has_audio": False,
            },
        },
        "observation.state": {
            "dtype": "float32",
            "shape": [S],
            "names": STATE_NAMES if S == len(STATE_NAMES) else None,
        },
        "action": {"dtype": "float32", "shape": [A], "names": ACTION_NAMES if A == len(ACTION_NAMES) else None},
        "hv": scalar("int64"),
        "h_star": scalar("int64"),
        "waypoints": {"dtype": "float32", "shape": [2 * P], "names": [f"{c}{i}" for i in range(P) for c in "xy"]},
        "waypoints_len": scalar("int64"),
        "prompt_kind": scalar("int64"),
        "subgoal": scalar("int64"),
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


def _stats(x: np.ndarray) -> dict[str, Any]:
    """LeRobot per-feature stats over axis 0 (min/max/mean/std/count + q01..q99)."""
    x = np.asarray(x, dtype=np.float64)
    out = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([x.shape[0]]),
    }
    qs = np.quantile(x, QUANTILES, axis=0)
    for q, v in zip(QUANTILES, qs):
        out[f"q{int(round(q * 100)):02d}"] = v
    return out


def _image_stats(frames: np.ndarray, max_frames: int = 64) -> dict[str, Any]:
    """Per-channel stats of uint8 frames in [0, 1], shaped [3, 1, 1] as LeRobot stores them."""
    idx = np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round().astype(int)
    px = frames[idx].reshape(-1, 3).astype(np.float64) / 255.0
    st = _stats(px)
    st["count"] = np.array([len(frames)])
    return {k: (v.reshape(3, 1, 1) if k != "count" else v) for k, v in st.items()}


def _aggregate(per_episode: list[dict[str, dict]]) -> dict[str, dict]:
    """Combine per-episode stats: exact min/max/mean/std, count-weighted quantiles (as LeRobot does)."""
    out: dict[str, dict] = {}
    for key in per_episode[0]:
        eps = [e[key] for e in per_episode]
        n = np.array([float(e["count"][0]) for e in eps])
        w = (n / n.sum()).reshape(-1, *([1] * np.ndim(eps[0]["mean"])))
        means = np.stack([e["mean"] for e in eps])
        mean = (w * means).sum(0)
        var = (w * (np.stack([e["std"] for e in eps]) ** 2 + (means - mean) ** 2)).sum(0)
        agg = {
            "min": np.stack([e["min"] for e in eps]).min(0),
            "max": np.stack([e["max"] for e in eps]).max(0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(n.sum())]),
        }
        for k in eps[0]:
            if k.startswith("q"):
                agg[k] = (w * np.stack([e[k] for e in eps])).sum(0)
        out[key] = agg
    return out


def _tolist(tree: dict) -> dict:
    return {k: (_tolist(v) if isinstance(v, dict) else np.asarray(v).tolist()) for k, v in tree.items()}


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet: `task_index` column, task strings as the (pandas) index named `task`."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


class _VideoWriter:
    """One mp4 per data file; frames get consecutive pts at 1/fps, so timestamps are exact."""

    def __init__(self, path: Path, H: int, W: int, cfg: LeRobotExportConfig):
        import av

        if H % 2 or W % 2:
            raise ValueError(f"yuv420p video needs even image sizes, got {H}x{W}; set image_size")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        opts = {"g": str(cfg.gop), "crf": str(cfg.crf)}
        if cfg.vcodec == "libsvtav1":
            opts["preset"] = "12"
        self.stream = self.container.add_stream(cfg.vcodec, rate=cfg.fps, options=opts)
        self.stream.width, self.stream.height, self.stream.pix_fmt = W, H, "yuv420p"
        self.stream.codec_context.time_base = Fraction(1, cfg.fps)
        self.n = 0

    def write(self, frames: np.ndarray) -> None:
        import av

        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.n
            self.n += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _prepare_episode(
    ep: Episode,
    n: int,
    frame_cursor: int,
    task_index: int,
    cfg: LeRobotExportConfig,
    prompt_fn: Callable | None,
    path: Path,
):
    """One episode as LeRobot frames: (uint8 frames [T, H, W, 3], pyarrow table, per-feature stats)."""
    import pyarrow as pa
    import torch

    from topovla_ms.data.loader import default_prompt_fn, resize_images

    T, P = ep.length, cfg.max_waypoints
    rgb = resize_images(torch.from_numpy(ep.rgb[:T]), tuple(cfg.image_size) if cfg.image_size else None)
    lens = ep.waypoints_len[:T]
    if T and lens.max() > P:
        raise ValueError(f"{path}: {lens.max()} waypoints > max_waypoints={P}")
    wp = np.zeros((T, P, 2), np.float32)
    k = min(P, ep.waypoints.shape[1])
    wp[:, :k] = ep.waypoints[:T, :k]
    if cfg.draw_prompts and (lens > 0).any():
        fn = prompt_fn or default_prompt_fn()
        rgb = torch.as_tensor(
            fn(rgb, torch.from_numpy(wp), torch.from_numpy(lens), torch.from_numpy(ep.prompt_kind[:T]))
        )
    frames = rgb.numpy()
    ts = (np.arange(T) / cfg.fps).astype(np.float32)
    vec = lambda x, d: pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(x).reshape(-1), pa.float32()), d)
    scalars = {
        "hv": ep.hv[:T],
        "h_star": np.full(T, ep.h_star),
        "waypoints_len": lens,
        "prompt_kind": ep.prompt_kind[:T],
        "subgoal": ep.subgoal[:T],
        "frame_index": np.arange(T),
        "episode_index": np.full(T, n),
        "index": frame_cursor + np.arange(T),
        "task_index": np.full(T, task_index),
    }
    cols = {
        "observation.state": vec(ep.state[:T], ep.state.shape[1]),
        "action": vec(ep.actions, ep.actions.shape[1]),
        "waypoints": vec(wp, 2 * P),
        "timestamp": pa.array(ts, pa.float32()),
        **{k: pa.array(v, pa.int64()) for k, v in scalars.items()},
    }
    order = [
        "observation.state",
        "action",
        "hv",
        "h_star",
        "waypoints",
        "waypoints_len",
        "prompt_kind",
        "subgoal",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]
    table = pa.table({k: cols[k] for k in order})
    stats = {
        cfg.image_key: _image_stats(frames),
        "observation.state": _stats(ep.state[:T]),
        "action": _stats(ep.actions),
        "waypoints": _stats(wp.reshape(T, -1)),
        "timestamp": _stats(ts[:, None]),
        **{k: _stats(np.asarray(v, np.float64)[:, None]) for k, v in scalars.items()},
    }
    return frames, table, stats


def export_lerobot(
    data_dirs: str | Path | Sequence[str | Path],
    out: str | Path,
    cfg: LeRobotExportConfig | None = None,
    *,
    prompt_fn: Callable | None = None,
) -> dict:
    """Write the selected episodes of one or more dataset folders as a LeRobot dataset (`cfg.version`).

    Returns the `info.json` dict. `prompt_fn(images, waypoints, lengths, kinds)` defaults to
    `topovla_ms.prompts.draw_prompts` (used only when `cfg.draw_prompts` and a frame has a prompt).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from topovla_ms.outdir import check_not_overlapping, staged_output

    cfg = cfg or LeRobotExportConfig()
    final = Path(out)
    dirs = [Path(data_dirs)] if isinstance(data_dirs, (str, Path)) else [Path(d) for d in data_dirs]
    check_not_overlapping(final, dirs)  # before reading anything: --out must never be (part of) the input
    selected: list[tuple[Dataset, EpisodeRecord]] = []
    for d in dirs:
        ds = Dataset(d)
        selected += [(ds, r) for r in ds.stored(success_only=cfg.success_only, sources=cfg.sources)]
    if not selected:
        raise ValueError(f"no stored episodes to export in {[str(d) for d in dirs]}")
    # written into a temporary sibling and swapped in at the end: a failed export leaves the old --out as it was
    with staged_output(final, overwrite=cfg.overwrite, inputs=dirs) as out:
        return _write_lerobot(selected, out, cfg, prompt_fn, pa, pq)


def _write_lerobot(selected, out: Path, cfg: LeRobotExportConfig, prompt_fn, pa, pq) -> dict:
    (out / "meta").mkdir(parents=True, exist_ok=True)
    v3 = cfg.version == "v3.0"

    tasks: list[str] = []
    features: dict | None = None
    ep_rows: list[dict] = []
    ep_stats: list[dict] = []
    frame_cursor = 0
    writer = video = None
    file_index = -1
    video_time = 0.0
    jsonl: dict[str, list[str]] = {"episodes": [], "episodes_stats": []}
    try:
        for n, (ds, rec) in enumerate(selected):
            path = ds.path(rec)
            ep: Episode = ds.read(rec, load_env_states=False)
            if ep.instruction not in tasks:
                tasks.append(ep.instruction)
            ti = tasks.index(ep.instruction)
            frames, table, st = _prepare_episode(ep, n, frame_cursor, ti, cfg, prompt_fn, path)
            T, (H, W) = ep.length, frames.shape[1:3]
            if features is None:
                features = _features(H, W, ep.state.shape[1], ep.actions.shape[1], cfg.max_waypoints, cfg)
            elif features[cfg.image_key]["shape"] != [H, W, 3]:
                raise ValueError(f"{path}: image size {H}x{W} differs from the first episode's; set image_size")
            ep_stats.append(st)
            chunk = n // CHUNKS_SIZE
            if v3:
                if n % cfg.episodes_per_file == 0:  # roll over to the next data/video file
                    if writer is not None:
                        writer.close()
                        video.close()
                    file_index += 1
                    video_time = 0.0
                    fchunk, fidx = divmod(file_index, CHUNKS_SIZE)
                    dp = out / DATA_PATH.format(chunk_index=fchunk, file_index=fidx)
                    dp.parent.mkdir(parents=True, exist_ok=True)
                    writer = pq.ParquetWriter(str(dp), table.schema)
                    video = _VideoWriter(
                        out / VIDEO_PATH.format(video_key=cfg.image_key, chunk_index=fchunk, file_index=fidx), H, W, cfg
                    )
                writer.write_table(table)
                video.write(frames)
                fchunk, fidx = divmod(file_index, CHUNKS_SIZE)
                row = {
                    "episode_index": n,
                    "tasks": [ep.instruction],
                    "length": T,
                    "data/chunk_index": fchunk,
                    "data/file_index": fidx,
                    "dataset_from_index": frame_cursor,
                    "dataset_to_index": frame_cursor + T,
                    f"videos/{cfg.image_key}/chunk_index": fchunk,
                    f"videos/{cfg.image_key}/file_index": fidx,
                    f"videos/{cfg.image_key}/from_timestamp": video_time,
                    f"videos/{cfg.image_key}/to_timestamp": video_time + T / cfg.fps,
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                    # provenance, so an exported frame can be traced to its recording
                    "source": ep.source,
                    "source_file": str(path),
                }
                for fk, fst in st.items():
                    for sk, sv in fst.items():
                        row[f"stats/{fk}/{sk}"] = np.asarray(sv).tolist()
                ep_rows.append(row)
                video_time += T / cfg.fps
            else:  # v2.1: one parquet and one mp4 per episode, jsonl metadata
                dp = out / DATA_PATH_V21.format(episode_chunk=chunk, episode_index=n)
                dp.parent.mkdir(parents=True, exist_ok=True)
                pq.write_table(table, str(dp))
                vw = _VideoWriter(
                    out / VIDEO_PATH_V21.format(episode_chunk=chunk, video_key=cfg.image_key, episode_index=n),
                    H,
                    W,
                    cfg,
                )
                vw.write(frames)
                vw.close()
                jsonl["episodes"].append(
                    json.dumps(
                        {
                            "episode_index": n,
                            "tasks": [ep.instruction],
                            "length": T,
                            "source": ep.source,
                            "source_file": str(path),
                        }
                    )
                )
                jsonl["episodes_stats"].append(json.dumps({"episode_index": n, "stats": _tolist(st)}))
            frame_cursor += T
    finally:
        if writer is not None:
            writer.close()
        if video is not None:
            video.close()

    n_eps = len(selected)
    stats = _tolist(_aggregate(ep_stats))
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    info = {
        "codebase_version": cfg.version,
        "robot_type": cfg.robot_type,
        "total_episodes": n_eps,
        "total_frames": frame_cursor,
        "total_tasks": len(tasks),
    }
    if v3:
        ep_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(ep_rows), str(ep_path))
        pq.write_table(_tasks_table(tasks), str(out / "meta" / "tasks.parquet"))
        info.update(
            chunks_size=CHUNKS_SIZE,
            data_files_size_in_mb=100,
            video_files_size_in_mb=500,
            fps=cfg.fps,
            splits={"train": f"0:{n_eps}"},
            data_path=DATA_PATH,
            video_path=VIDEO_PATH,
            features=features,
        )
    else:
        for name, lines in jsonl.items():
            (out / "meta" / f"{name}.jsonl").write_text("".join(line + "\n" for line in lines))
        (out / "meta" / "tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
        )
        info.update(
            total_videos=n_eps,
            total_chunks=(n_eps - 1) // CHUNKS_SIZE + 1,
            chunks_size=CHUNKS_SIZE,
            fps=cfg.fps,
            splits={"train": f"0:{n_eps}"},
            data_path=DATA_PATH_V21,
            video_path=VIDEO_PATH_V21,
            features=features,
        )
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


@dataclass
class LeRobotEpisode:
    """One episode read back from an exported LeRobot v3.0 dataset."""

    index: int
    task: str
    frames: np.ndarray  # uint8 [T, H, W, 3], decoded from the video
    columns: dict[str, np.ndarray]  # every data column of the episode's rows


def read_lerobot(root: str | Path, episodes: Sequence[int] | None = None) -> tuple[dict, list[LeRobotEpisode]]:
    """Read an exported dataset (v3.0 or v2.1) back with pyarrow + PyAV, no LeRobot needed: `(info, episodes)`.

    Checks what LeRobot relies on: frame counts, contiguous global indices, per-episode video
    timestamps that land on the episode's frames, task lookup.
    """
    import av
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"not a LeRobot dataset (no meta/info.json): {root}")
    info = json.loads(info_path.read_text())
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise ValueError(f"{root}: codebase_version {version!r}, expected one of {VERSIONS}")
    video_key = next(k for k, v in info["features"].items() if v["dtype"] == "video")
    cs = info.get("chunks_size", CHUNKS_SIZE)
    if version == "v3.0":
        tasks_tbl = pq.read_table(root / "meta" / "tasks.parquet").to_pydict()
        task_of = dict(zip(tasks_tbl["task_index"], tasks_tbl["task"]))
        rows = [
            r for f in sorted((root / "meta" / "episodes").rglob("*.parquet")) for r in pq.read_table(f).to_pylist()
        ]
        locate = lambda r: (
            root / info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]),
            root
            / info["video_path"].format(
                video_key=video_key,
                chunk_index=r[f"videos/{video_key}/chunk_index"],
                file_index=r[f"videos/{video_key}/file_index"],
            ),
            r[f"videos/{video_key}/from_timestamp"],
        )
    else:
        lines = lambda name: [json.loads(x) for x in (root / "meta" / name).read_text().splitlines() if x.strip()]
        task_of = {t["task_index"]: t["task"] for t in lines("tasks.jsonl")}
        rows, start = [], 0
        for r in sorted(lines("episodes.jsonl"), key=lambda r: r["episode_index"]):
            rows.append({**r, "dataset_from_index": start, "dataset_to_index": start + r["length"]})
            start += r["length"]
        locate = lambda r: (
            root / info["data_path"].format(episode_chunk=r["episode_index"] // cs, episode_index=r["episode_index"]),
            root
            / info["video_path"].format(
                episode_chunk=r["episode_index"] // cs, video_key=video_key, episode_index=r["episode_index"]
            ),
            0.0,
        )
    want = set(range(len(rows))) if episodes is None else set(episodes)
    out = []
    cache: dict[Path, dict[float, np.ndarray]] = {}
    for r in rows:
        if r["episode_index"] not in want:
            continue
        dp, vp, t0 = locate(r)
        tbl = pq.read_table(dp).to_pydict()
        lo, hi = r["dataset_from_index"], r["dataset_to_index"]
        sel = [i for i, g in enumerate(tbl["index"]) if lo <= g < hi]
        cols = {k: np.asarray([tbl[k][i] for i in sel]) for k in tbl}
        if len(sel) != r["length"] or not (cols["episode_index"] == r["episode_index"]).all():
            raise ValueError(f"{dp}: episode {r['episode_index']} has {len(sel)} rows, meta says {r['length']}")
        if vp not in cache:
            with av.open(str(vp)) as c:
                cache[vp] = {
                    round(float(f.pts * f.time_base), 4): f.to_ndarray(format="rgb24") for f in c.decode(video=0)
                }
        try:
            frames = np.stack([cache[vp][round(t0 + float(ts), 4)] for ts in cols["timestamp"]])
        except KeyError as e:
            raise ValueError(f"{vp}: no frame at timestamp {e} for episode {r['episode_index']}") from None
        out.append(
            LeRobotEpisode(
                index=r["episode_index"], task=task_of[int(cols["task_index"][0])], frames=frames, columns=cols
            )
        )
    return info, out
