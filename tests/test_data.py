"""Dataset layer: episode format round trip, crash safety, corrupt files, loader chunks and prompts, config."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from topovla_ms.config import ConfigError, load_config, save_config
from topovla_ms.data.format import (
    MANIFEST,
    CorruptEpisodeError,
    Dataset,
    DatasetWriter,
    Episode,
    read_episode,
    write_episode,
)
from topovla_ms.data.loader import LoaderConfig, action_chunks, build_replay_buffer, iter_frames
from topovla_ms.data.synthetic import synthetic_episode

ARRAY_FIELDS = [
    "actions",
    "terminated",
    "truncated",
    "success",
    "rewards",
    "rgb",
    "state",
    "hv",
    "hv_value",
    "hv_valid",
    "ee_pose",
    "subgoal",
    "waypoints",
    "waypoints_len",
    "prompt_kind",
    "camera_intrinsic",
    "camera_extrinsic",
]
META_FIELDS = [
    "task",
    "instruction",
    "h_star",
    "source",
    "env_id",
    "env_kwargs",
    "max_episode_steps",
    "control_mode",
    "seed",
    "subgoal_names",
    "info",
]


def assert_same_episode(a: Episode, b: Episode) -> None:
    for name in ARRAY_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    for name in META_FIELDS:
        assert getattr(a, name) == getattr(b, name), name
    for group in a.env_states:
        for key in a.env_states[group]:
            np.testing.assert_array_equal(a.env_states[group][key], b.env_states[group][key])


@pytest.mark.parametrize("source", ["nominal", "correction", "continuation"])
def test_write_read_round_trip_preserves_every_field(tmp_path, source):
    ep = synthetic_episode(12, seed=3, source=source)
    h5 = write_episode(tmp_path, "ep_000000", ep)
    back = read_episode(h5)
    assert_same_episode(ep, back)
    assert back.reset_kwargs == {"seed": 3}
    if source != "nominal":
        assert back.waypoints_len.max() > 0 and (back.prompt_kind > 0).any()
    assert not list(tmp_path.glob("*.tmp"))


def test_file_layout_is_maniskill_trajectory_format(tmp_path):
    ep = synthetic_episode(7, seed=1)
    h5 = write_episode(tmp_path, "ep_000000", ep)
    meta = json.loads(h5.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == "TopoBoxPickup-v1"
    e0 = meta["episodes"][0]
    assert e0["episode_id"] == 0 and e0["elapsed_steps"] == 7 and e0["episode_seed"] == 1
    assert e0["reset_kwargs"]["seed"] == e0["episode_seed"]  # what replay_trajectory asserts
    with h5py.File(h5) as f:
        g = f["traj_0"]
        assert g["actions"].shape == (7, 14) and g["actions"].dtype == np.float32
        assert g["terminated"].shape == g["truncated"].shape == g["success"].shape == (7,)
        assert g["env_states/actors/box"].shape == (8, 13)
        assert g["obs/rgb"].shape == (8, 48, 64, 3) and g["obs/rgb"].dtype == np.uint8
        assert g["extras/ee_pose"].shape == (8, 2, 7)
        assert g.attrs["camera_extrinsic"].shape == (3, 4)
        assert g.attrs["source"] == "nominal" and int(g.attrs["h_star"]) == 1
    # mani_skill's own helpers slice our env_states into per-step state dicts
    from mani_skill.trajectory import utils as tu

    with h5py.File(h5) as f:
        states = tu.dict_to_list_of_dicts(f["traj_0/env_states"])
    assert len(states) == 8 and states[3]["articulations"]["panda-1"].shape == (31,)


def test_episode_validation_rejects_bad_input():
    base = vars(synthetic_episode(5))
    with pytest.raises(ValueError, match="rgb"):
        Episode(**{**base, "rgb": np.zeros((5, 4, 4, 3), np.uint8)})
    bad_state = base["state"].copy()
    bad_state[2, 0] = np.nan
    with pytest.raises(ValueError, match="state contains NaN"):
        Episode(**{**base, "state": bad_state})
    with pytest.raises(ValueError, match="source"):
        Episode(**{**base, "source": "teleop"})
    with pytest.raises(ValueError, match="waypoints_len"):
        Episode(**{**base, "waypoints_len": np.full(6, 99)})
    with pytest.raises(ValueError, match="prompt_kind"):
        Episode(**{**base, "waypoints_len": np.full(6, 1)})  # waypoints on a nominal (kind 0) step


def test_truncated_and_incomplete_files_name_the_file(tmp_path):
    h5 = write_episode(tmp_path, "ep_000000", synthetic_episode(10, seed=0))
    data = h5.read_bytes()
    h5.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptEpisodeError, match="ep_000000.h5"):
        read_episode(h5)
    h5b = write_episode(tmp_path, "ep_000001", synthetic_episode(10, seed=1))
    h5b.with_suffix(".json").unlink()
    with pytest.raises(CorruptEpisodeError, match="ep_000001.h5: incomplete"):
        read_episode(h5b)
    h5c = write_episode(tmp_path, "ep_000002", synthetic_episode(10, seed=2))
    with h5py.File(h5c, "a") as f:
        del f["traj_0/extras/hv"]
    with pytest.raises(CorruptEpisodeError, match="ep_000002.h5: missing field"):
        read_episode(h5c)
    h5c.with_suffix(".json").write_text("{not json")
    with pytest.raises(CorruptEpisodeError, match="ep_000002.json"):
        read_episode(h5c)
    with pytest.raises(FileNotFoundError, match="ep_000009.h5"):
        read_episode(tmp_path / "ep_000009.h5")


def test_crash_during_write_leaves_dataset_readable_and_resumable(tmp_path, monkeypatch):
    w = DatasetWriter(tmp_path, {"seed": 0})
    w.add(synthetic_episode(6, seed=0), index=0)
    real_replace = os.replace

    def crash(src, dst):  # the process "dies" after the temp file is written, before it is renamed
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        w.add(synthetic_episode(6, seed=1), index=1)
    monkeypatch.setattr(os, "replace", real_replace)
    assert list(tmp_path.glob("*.tmp"))  # debris under temporary names only
    ds = Dataset(tmp_path)
    assert [r.index for r in ds.records] == [0] and len(list(ds)) == 1
    with pytest.raises(ValueError, match="--resume"):
        DatasetWriter(tmp_path, {"seed": 0})
    with pytest.raises(ValueError, match="different config"):
        DatasetWriter(tmp_path, {"seed": 1}, resume=True)
    w2 = DatasetWriter(tmp_path, {"seed": 0}, resume=True)
    assert w2.done_indices == {0} and not list(tmp_path.glob("*.tmp"))
    w2.add(synthetic_episode(6, seed=1), index=1)
    w2.add(synthetic_episode(6, seed=2, success=False), index=2, store=False)
    ds = Dataset(tmp_path)
    assert ds.summary() == {"episodes": 3, "successful": 2, "stored": 2, "mean_length": 6.0}


def test_corrupt_manifest_is_reported(tmp_path):
    DatasetWriter(tmp_path, {}).add(synthetic_episode(4), index=0)
    (tmp_path / MANIFEST).write_text('{"episodes": 3}')
    with pytest.raises(CorruptEpisodeError, match="manifest.json"):
        Dataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        Dataset(tmp_path / "nothing")


def test_action_chunks_pad_at_episode_end():
    actions = torch.arange(5, dtype=torch.float32)[:, None].repeat(1, 2)
    chunk, pad = action_chunks(actions, 4)
    assert chunk.shape == (5, 4, 2) and pad.shape == (5, 4)
    assert chunk[0, :, 0].tolist() == [0, 1, 2, 3] and not pad[0].any()
    assert chunk[3, :, 0].tolist() == [3, 4, 4, 4] and pad[3].tolist() == [False, False, True, True]
    assert chunk[4, :, 0].tolist() == [4, 4, 4, 4] and pad[4].tolist() == [False, True, True, True]


def _dataset(root: Path, specs) -> Path:
    w = DatasetWriter(root, {})
    for i, (T, source, success) in enumerate(specs):
        ep = synthetic_episode(T, seed=i, source=source, success=success)
        w.add(ep, index=i, store=True)
    return root


def test_replay_buffer_frames_match_episodes(tmp_path):
    root = _dataset(tmp_path / "d", [(7, "nominal", True), (12, "correction", True), (5, "nominal", False)])
    cfg = LoaderConfig(
        chunk_size=10, image_size=None, draw_prompts=False, batch_size=4, scratch_dir=str(tmp_path / "mm")
    )
    buf, info = build_replay_buffer(root, cfg)
    assert info.num_episodes == 2 and info.num_frames == 19 and len(buf) == 19  # the failed one is left out
    assert info.instructions == ["pick up the box by its handles"] and info.image_size == (48, 64)
    all_td = buf[:]
    eps = [read_episode(f) for f in info.episode_files]
    for i in range(len(buf)):
        e, t = int(all_td["episode_index"][i]), int(all_td["frame_index"][i])
        ep = eps[e]
        np.testing.assert_array_equal(all_td["rgb"][i].numpy(), ep.rgb[t])
        np.testing.assert_array_equal(all_td["state"][i].numpy(), ep.state[t])
        assert int(all_td["hv"][i]) == ep.hv[t] and int(all_td["h_star"][i]) == ep.h_star
        assert bool(all_td["hv_valid"][i]) == ep.hv_valid[t]
        L = int(all_td["waypoints_len"][i])
        assert L == ep.waypoints_len[t] and int(all_td["prompt_kind"][i]) == ep.prompt_kind[t]
        np.testing.assert_array_equal(all_td["waypoints"][i, :L].numpy(), ep.waypoints[t, :L])
        n_valid = min(10, ep.length - t)
        np.testing.assert_array_equal(all_td["action_chunk"][i, :n_valid].numpy(), ep.actions[t : t + n_valid])
        assert all_td["action_is_pad"][i].tolist() == [k >= n_valid for k in range(10)]
    batch = buf.sample()
    assert batch["rgb"].shape == (4, 48, 64, 3) and batch["rgb"].dtype == torch.uint8
    assert batch["action_chunk"].shape == (4, 10, 14) and batch["waypoints"].shape == (4, 16, 2)
    only_corr, info2 = build_replay_buffer(
        root, LoaderConfig(sources=("correction",), image_size=(32, 32), draw_prompts=False, batch_size=3)
    )
    assert info2.num_frames == 12 and only_corr.sample()["rgb"].shape == (3, 32, 32, 3)


def test_balanced_sampler_draws_every_class_equally(tmp_path):
    """balance_key="hv": each h^v value is drawn ~equally often however rare it is in the frames; the
    uniform sampler follows the frame counts. Unknown keys are refused."""
    root = _dataset(tmp_path / "d", [(9, "nominal", True), (40, "correction", True), (13, "continuation", True)])
    uniform, _ = build_replay_buffer(
        root, LoaderConfig(chunk_size=2, image_size=(8, 8), draw_prompts=False, batch_size=6000, seed=1)
    )
    labels = uniform[:]["hv"].flatten()
    values, counts = labels.unique(return_counts=True)
    assert len(values) >= 2 and counts.min() < counts.max()  # imbalanced to begin with
    balanced, _ = build_replay_buffer(
        root,
        LoaderConfig(chunk_size=2, image_size=(8, 8), draw_prompts=False, batch_size=6000, seed=1, balance_key="hv"),
    )
    got = balanced.sample()["hv"].flatten()
    share = torch.stack([(got == v).float().mean() for v in values])
    assert torch.allclose(share, torch.full_like(share, 1 / len(values)), atol=0.03), share
    assert balanced.sampler.class_counts(balanced.storage) == {int(v): int(c) for v, c in zip(values, counts)}
    plain = uniform.sample()["hv"].flatten()
    expect = counts.float() / counts.sum()
    assert torch.allclose(torch.stack([(plain == v).float().mean() for v in values]), expect, atol=0.03)
    # frames of one class are drawn uniformly: every frame index shows up
    assert balanced.sample()["frame_index"].unique().numel() == 40
    with pytest.raises(ValueError, match="balance_key"):
        LoaderConfig(balance_key="rgb")


def test_replay_buffer_draws_prompts_at_read_time(tmp_path):
    root = _dataset(tmp_path / "d", [(10, "continuation", True)])
    calls = []

    def fake_draw(rgb, wp, lens, kinds):
        calls.append(int((lens > 0).sum()))
        out = rgb.clone()
        out[lens > 0] = 255
        return out

    buf, _ = build_replay_buffer(root, LoaderConfig(image_size=(16, 16), batch_size=10), prompt_fn=fake_draw)
    b = buf.sample()
    prompted = b["waypoints_len"] > 0
    assert prompted.any() and (~prompted).any() and calls
    assert (b["rgb"][prompted] == 255).all()
    assert not (b["rgb"][~prompted] == 255).all()
    stored = buf.storage[:]["rgb"]  # the storage itself stays unprompted
    assert not (stored == 255).all(dim=(1, 2, 3)).any()


def test_replay_buffer_with_real_prompt_renderer(tmp_path):
    pytest.importorskip("topovla_ms.prompts")
    root = _dataset(tmp_path / "d", [(8, "correction", True)])
    buf, _ = build_replay_buffer(root, LoaderConfig(image_size=(64, 64), batch_size=8, seed=1))
    raw, _ = build_replay_buffer(root, LoaderConfig(image_size=(64, 64), batch_size=8, seed=1, draw_prompts=False))
    a, b = buf.sample(), raw.sample()
    assert torch.equal(a["frame_index"], b["frame_index"])  # same seed, same frames
    changed = (a["rgb"] != b["rgb"]).flatten(1).any(1)
    assert torch.equal(changed, a["waypoints_len"] > 0)


def test_iter_frames_for_the_vlm(tmp_path):
    root = _dataset(tmp_path / "d", [(6, "nominal", True), (6, "correction", True)])
    frames = list(iter_frames(root))
    assert len(frames) == 14  # T + 1 observations each
    corr = [f for f in frames if f.source == "correction"]
    assert corr[0].waypoints.shape[0] == corr[0].waypoints.shape[0] > 0 and corr[0].prompt_kind == 1
    assert all(f.waypoints.shape == (0, 2) for f in frames if f.source == "nominal")
    every = list(iter_frames(root, every=3, image_size=(24, 24)))
    assert [f.frame_index for f in every] == [0, 3, 6, 0, 3, 6] and every[0].image.shape == (24, 24, 3)


def test_loader_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        build_replay_buffer(tmp_path / "missing")
    root = _dataset(tmp_path / "d", [(5, "nominal", False)])
    with pytest.raises(ValueError, match="no stored episodes"):
        build_replay_buffer(root)
    with pytest.raises(ValueError, match="sources"):
        LoaderConfig(sources=("human",))
    root2 = _dataset(tmp_path / "e", [(6, "correction", True)])
    with pytest.raises(ValueError, match="max_waypoints"):
        build_replay_buffer(root2, LoaderConfig(max_waypoints=2, image_size=None))


@dataclass
class _Inner:
    lr: float = 1e-3
    sizes: tuple[int, int] = (224, 224)


@dataclass
class _Cfg:
    name: str = "x"
    steps: int = 10
    flag: bool = False
    path: str | None = None
    inner: _Inner = field(default_factory=_Inner)


def test_load_config_yaml_overrides_and_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("steps: 5\ninner:\n  lr: 0.5\n")
    cfg = load_config(_Cfg, p, ["inner.sizes=[64, 32]", "flag=true", "name=abc"])
    assert cfg == _Cfg(name="abc", steps=5, flag=True, inner=_Inner(lr=0.5, sizes=(64, 32)))
    save_config(cfg, tmp_path / "out.yaml")
    assert load_config(_Cfg, tmp_path / "out.yaml") == cfg
    with pytest.raises(ConfigError, match=r"c.yaml: inner: unknown key\(s\) \['lrr'\]"):
        p.write_text("inner:\n  lrr: 1\n")
        load_config(_Cfg, p)
    with pytest.raises(ConfigError, match="steps: expected an int"):
        load_config(_Cfg, {"steps": "many"})
    with pytest.raises(ConfigError, match="key=value"):
        load_config(_Cfg, None, ["steps"])
    with pytest.raises(FileNotFoundError):
        load_config(_Cfg, tmp_path / "nope.yaml")


def _export_source(tmp_path: Path) -> tuple[Path, list[Episode]]:
    root = tmp_path / "src"
    w = DatasetWriter(root, {})
    eps = []
    for i, (T, source, ok) in enumerate(
        [(9, "nominal", True), (11, "correction", True), (6, "nominal", False), (7, "continuation", True)]
    ):
        ep = synthetic_episode(T, seed=i, source=source, success=ok, image_size=(48, 64))
        w.add(ep, index=i)
        if ok:
            eps.append(ep)
    return root, eps


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_lerobot_export_round_trip(tmp_path, version):
    from topovla_ms.data.export_lerobot import LeRobotExportConfig, export_lerobot, read_lerobot

    root, eps = _export_source(tmp_path)
    out = tmp_path / "lerobot"
    cfg = LeRobotExportConfig(version=version, image_size=None, draw_prompts=False, episodes_per_file=2)
    info = export_lerobot(root, out, cfg)
    assert info["codebase_version"] == version and info["total_episodes"] == 3
    assert info["total_frames"] == sum(e.length for e in eps) == 27
    assert info["features"]["observation.images.scene"]["shape"] == [48, 64, 3]
    files = sorted(p.name for p in (out / "data" / "chunk-000").iterdir())
    if version == "v3.0":
        assert files == ["file-000.parquet", "file-001.parquet"]
    else:
        assert files == [f"episode_{i:06d}.parquet" for i in range(3)]
        assert len((out / "meta" / "episodes_stats.jsonl").read_text().splitlines()) == 3
    _, back = read_lerobot(out)
    start = 0
    for e, b in zip(eps, back):
        T = e.length
        np.testing.assert_array_equal(b.columns["action"], e.actions)
        np.testing.assert_array_equal(b.columns["observation.state"], e.state[:T])
        np.testing.assert_array_equal(b.columns["hv"], e.hv[:T])
        np.testing.assert_array_equal(b.columns["frame_index"], np.arange(T))
        np.testing.assert_array_equal(b.columns["index"], start + np.arange(T))
        L = e.waypoints_len[:T]
        np.testing.assert_array_equal(b.columns["waypoints_len"], L)
        wp = b.columns["waypoints"].reshape(T, -1, 2)
        for t in range(T):
            np.testing.assert_array_equal(wp[t, : L[t]], e.waypoints[t, : L[t]])
        assert b.frames.shape == (T, 48, 64, 3) and b.task == e.instruction
        err = np.abs(b.frames.astype(int) - e.rgb[:T].astype(int)).mean()
        assert err < 4.0, err  # lossy h264 at crf 18, but the right frames in the right order
        start += T
    stats = json.loads((out / "meta" / "stats.json").read_text())
    all_actions = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], all_actions.std(0), rtol=1e-5, atol=1e-6)
    assert np.array(stats["observation.images.scene"]["mean"]).shape == (3, 1, 1)
    with pytest.raises(ValueError, match="not empty"):
        export_lerobot(root, out, cfg)


def test_lerobot_export_draws_prompts(tmp_path):
    from topovla_ms.data.export_lerobot import LeRobotExportConfig, export_lerobot, read_lerobot

    root, eps = _export_source(tmp_path)
    cfg = LeRobotExportConfig(image_size=(32, 32), sources=("correction",), draw_prompts=True)
    marked = []

    def fake_draw(rgb, wp, lens, kinds):
        marked.append(int((lens > 0).sum()))
        out = rgb.clone()
        out[lens > 0] = 0
        return out

    export_lerobot(root, tmp_path / "p", cfg, prompt_fn=fake_draw)
    _, (b,) = read_lerobot(tmp_path / "p")
    prompted = b.columns["waypoints_len"] > 0
    assert marked == [int(prompted.sum())] and prompted.any() and (~prompted).any()
    assert b.frames[prompted].mean() < 10 < b.frames[~prompted].mean()


@pytest.mark.slow
def test_lerobot_library_reads_the_export(tmp_path):
    """Cross-check with LeRobot itself (Python 3.12 venv from scripts/setup_lerobot.sh): v3.0 loads, v2.1
    goes through LeRobot's v2.1 -> v3.0 converter and then loads."""
    import subprocess

    py = Path(__file__).resolve().parents[1] / ".venv-lerobot" / "bin" / "python"
    if not py.exists():
        pytest.skip("optional LeRobot venv not installed (make setup-lerobot)")
    from topovla_ms.data.export_lerobot import LeRobotExportConfig, export_lerobot

    root, eps = _export_source(tmp_path)
    export_lerobot(root, tmp_path / "lr", LeRobotExportConfig(image_size=(32, 32), draw_prompts=False))
    export_lerobot(
        root, tmp_path / "lr21", LeRobotExportConfig(version="v2.1", image_size=(32, 32), draw_prompts=False)
    )
    script = (
        "import sys, json\n"
        "from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
        "if len(sys.argv) > 2:  # v2.1: LeRobot's official converter must accept it\n"
        "    from lerobot.scripts.convert_dataset_v21_to_v30 import convert_dataset\n"
        "    convert_dataset('local/x', root=sys.argv[1], push_to_hub=False)\n"
        "ds = LeRobotDataset('local/x', root=sys.argv[1], video_backend='pyav',\n"
        "                    delta_timestamps={'action': [i / 20 for i in range(10)]})\n"
        "x = ds[len(ds) - 3]\n"
        "print(json.dumps({'n': len(ds), 'eps': ds.num_episodes, 'img': list(x['observation.images.scene'].shape),\n"
        "                  'pad': x['action_is_pad'].tolist(), 'task': x['task'], 'a0': x['action'][0].tolist()}))\n"
    )
    for args in ([str(tmp_path / "lr")], [str(tmp_path / "lr21"), "v2.1"]):
        r = subprocess.run([str(py), "-c", script, *args], capture_output=True, timeout=600)
        assert r.returncode == 0, r.stderr.decode()[-3000:]
        got = json.loads(r.stdout.decode().strip().splitlines()[-1])
        assert got["n"] == 27 and got["eps"] == 3 and got["img"] == [3, 32, 32]
        assert got["pad"] == [False] * 3 + [True] * 7 and got["task"] == eps[-1].instruction
        np.testing.assert_allclose(got["a0"], eps[-1].actions[-3], rtol=1e-6)


def test_llamafactory_export_round_trip(tmp_path):
    import cv2

    from topovla_ms.data.export_llamafactory import LlamaFactoryExportConfig, export_llamafactory
    from topovla_ms.prompts import parse_hv, parse_waypoints

    root, eps = _export_source(tmp_path)
    out = tmp_path / "lf"
    counts = export_llamafactory(root, out, LlamaFactoryExportConfig(name="box", every=2))
    n_frames = sum(len(range(0, e.length + 1, 2)) for e in eps)
    n_valid = sum(int(e.hv_valid[::2].sum()) for e in eps)
    assert counts == {"images": n_frames, "hv_examples": n_valid, "waypoint_examples": n_frames}
    info = json.loads((out / "dataset_info.json").read_text())
    assert set(info) == {"box_hv", "box_waypoints"}
    assert info["box_hv"]["formatting"] == "sharegpt" and info["box_hv"]["columns"] == {
        "messages": "messages",
        "images": "images",
    }
    hv_ex = json.loads((out / "box_hv.json").read_text())
    wp_ex = json.loads((out / "box_waypoints.json").read_text())
    assert len(hv_ex) == n_valid and len(wp_ex) == n_frames
    by_ep = {Path(f"ep_{i:06d}"): e for i, e in zip([0, 1, 3], eps)}
    for ex in wp_ex:
        user, asst = ex["messages"]
        assert user["role"] == "user" and asst["role"] == "assistant"
        assert user["content"].count("<image>") == len(ex["images"]) == 1
        img_path = out / ex["images"][0]
        ep = by_ep[Path(img_path.parent.name)]
        t = int(img_path.stem)
        img = cv2.imread(str(img_path))[..., ::-1]
        np.testing.assert_array_equal(img, ep.rgb[t])  # png: lossless, raw (unprompted) frame
        wp, err = parse_waypoints(asst["content"])
        assert err is None and wp.shape[0] == ep.waypoints_len[t]
        np.testing.assert_allclose(wp.numpy(), ep.waypoints[t, : ep.waypoints_len[t]], atol=1e-3)
        assert f"h^v = {ep.hv[t]}" in user["content"] and f"h^v* = {ep.h_star}" in user["content"]
        assert ep.instruction in user["content"]
    for ex in hv_ex:
        p = out / ex["images"][0]
        ep, t = by_ep[Path(p.parent.name)], int(p.stem)
        assert parse_hv(ex["messages"][1]["content"]) == (int(ep.hv[t]), None) and ep.hv_valid[t]
    assert any(ex["messages"][1]["content"] == "<wp></wp>" for ex in wp_ex)  # nominal frames: no prompt


def test_export_cli(tmp_path, capsys):
    from topovla_ms.cli import main

    root, _ = _export_source(tmp_path)
    assert (
        main(["export", "--format", "llamafactory", "--data", str(root), "--out", str(tmp_path / "a"), "--every", "5"])
        == 0
    )
    assert "hv_examples" in capsys.readouterr().out
    assert (
        main(
            [
                "export",
                "--format",
                "lerobot",
                "--data",
                str(root),
                "--out",
                str(tmp_path / "b"),
                "--image-size",
                "32",
                "32",
                "--sources",
                "nominal",
                "--lerobot-version",
                "v2.1",
            ]
        )
        == 0
    )
    assert "LeRobot v2.1 dataset" in (o := capsys.readouterr().out) and "1 episodes" in o
    assert (
        main(["export", "--format", "lerobot", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "c")]) == 2
    )


def test_two_writers_on_one_folder_see_each_other(tmp_path):
    a = DatasetWriter(tmp_path, {"k": 1})
    b = DatasetWriter(tmp_path, {"k": 1}, resume=True)  # e.g. a second run started by mistake
    a.add(synthetic_episode(4, seed=0), index=0)
    b.add(synthetic_episode(4, seed=1), index=1)
    with pytest.raises(ValueError, match="episode 0 is already"):
        b.add(synthetic_episode(4, seed=0), index=0)
    assert a.add(synthetic_episode(4, seed=2)).index == 2  # the next free index counts b's episode
    assert [r.index for r in Dataset(tmp_path).records] == [0, 1, 2]
