"""The PEEK baseline end to end: object points -> stored episodes -> packed labels in the loader ->
PEEK-drawn batches -> PEEK's VLM trained through `train_vlm` -> `predict_peek` -> the evaluator's drawing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from topovla_ms.data.format import DatasetWriter, Episode
from topovla_ms.data.loader import LoaderConfig, build_replay_buffer, episode_peek_fields, peek_gripper_closed
from topovla_ms.data.synthetic import FakeTaskEnv, synthetic_episode
from topovla_ms.peek import (
    DEFAULT_PEEK_STYLE,
    PEEK_KEYS,
    draw_peek,
    episode_peek_labels,
    pack_peek,
    peek_region,
    unpack_peek,
)
from topovla_ms.prompts import Camera

IMAGE = (48, 64)


pytestmark = pytest.mark.usefixtures("one_thread")


def _dataset(root, episodes: int = 2, T: int = 12, points: int = 10) -> list[Episode]:
    w = DatasetWriter(root, {"test": "peek"})
    eps = [
        synthetic_episode(T, seed=i, image_size=IMAGE, object_points=points, with_env_states=False)
        for i in range(episodes)
    ]
    for ep in eps:
        w.add(ep)
    return eps


def _frames(buf) -> dict:
    """Every stored frame, keyed by (episode_index, frame_index) (the storage itself, no transform)."""
    td = buf.storage[:]
    return {(int(e), int(f)): i for i, (e, f) in enumerate(zip(td["episode_index"], td["frame_index"]))}, td


def test_gripper_commands_split_subtrajectories_at_the_close():
    ep = synthetic_episode(10, object_points=6)
    g = peek_gripper_closed(ep.actions)
    assert g.shape == (11, 2) and not g[:5, 0].any() and g[5:, 0].all() and not g[:, 1].any()
    with pytest.raises(ValueError, match="flattened"):
        peek_gripper_closed(np.zeros((10, 7)))


def test_peek_labels_in_the_buffer_match_episode_peek_labels(tmp_path):
    eps = _dataset(tmp_path / "d")
    buf, info = build_replay_buffer(tmp_path / "d", LoaderConfig(prompts="peek", image_size=None, batch_size=4))
    index, td = _frames(buf)
    assert info.num_frames == sum(e.length for e in eps) == td.batch_size[0]
    for e, ep in enumerate(eps):
        cam = Camera(ep.camera_intrinsic, ep.camera_extrinsic, *IMAGE)
        want = episode_peek_labels(
            ep.ee_pose[..., :3], ep.object_points, cam, gripper_closed=peek_gripper_closed(ep.actions)
        )
        assert len(want) == ep.length + 1
        packed = pack_peek(want[: ep.length], 2, 8, 16)
        rows = torch.tensor([index[(e, t)] for t in range(ep.length)])
        for k in PEEK_KEYS:
            assert torch.equal(td[k][rows], packed[k]), k
        # the recipe gives real content: both arms' paths at the start, masks on the object and grippers
        assert (packed["peek_paths_len"][0] > 0).all() and (packed["peek_mask_len"] > 0).all()
    # sampled batches carry the fields too; "ours" (the default) stays as it was, without them
    assert set(PEEK_KEYS) <= set(buf.sample().keys())
    plain, _ = build_replay_buffer(tmp_path / "d", LoaderConfig(image_size=None, batch_size=4))
    assert not set(PEEK_KEYS) & set(plain.sample().keys())


def test_peek_batches_black_out_everything_outside_the_masks(tmp_path):
    eps = _dataset(tmp_path / "d", episodes=1)
    buf, _ = build_replay_buffer(tmp_path / "d", LoaderConfig(prompts="peek", image_size=None, batch_size=8, seed=3))
    batch = buf.sample()
    style = DEFAULT_PEEK_STYLE
    r = style.mask_px(*IMAGE)
    for i, pr in enumerate(unpack_peek({k: batch[k] for k in PEEK_KEYS})):
        raw = eps[0].rgb[int(batch["frame_index"][i])]
        img = batch["rgb"][i].numpy()
        assert np.array_equal(img, np.asarray(draw_peek(raw, pr, None, style)))  # the evaluator's drawing
        keep = peek_region(IMAGE, torch.cat([pr.mask_points, *pr.paths]), r)
        assert keep.any() and not keep.all()
        outside = img[~keep]
        red_path = (outside[:, 1] == 0) & (outside[:, 2] == 0) & (outside[:, 0] > 0)
        assert (outside[~red_path] == 0).all()  # black, except where a path crosses the dark part
        inside_raw = raw[keep]
        same = (img[keep] == inside_raw).all(-1)
        assert same.mean() > 0.6  # masked regions keep the observation (the path covers a little of it)
    # "none" and draw_prompts=False leave the observations raw, labels still in the batch
    for cfg in (
        LoaderConfig(prompts="peek", draw_prompts=False, image_size=None),
        LoaderConfig(prompts="none", image_size=None),
    ):
        b, _ = build_replay_buffer(tmp_path / "d", cfg)
        s = b.sample()
        raws = np.stack([eps[0].rgb[int(t)] for t in s["frame_index"]])
        assert np.array_equal(s["rgb"].numpy(), raws)


def test_peek_loader_errors_are_clear(tmp_path):
    w = DatasetWriter(tmp_path / "old", {})
    w.add(synthetic_episode(6, image_size=IMAGE, with_env_states=False))  # recorded without object points
    with pytest.raises(ValueError, match="object_points"):
        build_replay_buffer(tmp_path / "old", LoaderConfig(prompts="peek"))
    with pytest.raises(ValueError, match="prompts must be"):
        LoaderConfig(prompts="arrows")
    with pytest.raises(ValueError, match="max_mask_points"):
        LoaderConfig(prompts="peek", peek_max_mask_points=4)
    with pytest.raises(ValueError, match="prompt_fn"):
        build_replay_buffer(tmp_path / "old", LoaderConfig(prompts="peek"), prompt_fn=lambda *a: a[0])
    ep = synthetic_episode(6, image_size=IMAGE, object_points=4, with_env_states=False)
    ep.object_points = ep.object_points[:-1]
    with pytest.raises(ValueError, match="object_points"):
        ep.validate()


def test_object_points_round_trip_on_disk(tmp_path):
    from topovla_ms.data.format import read_episode, write_episode

    ep = synthetic_episode(7, image_size=IMAGE, object_points=5, with_env_states=False)
    back = read_episode(write_episode(tmp_path, "ep_000000", ep))
    assert back.object_points.dtype == np.float32 and np.array_equal(back.object_points, ep.object_points)
    plain = read_episode(write_episode(tmp_path, "ep_000001", synthetic_episode(3, image_size=IMAGE)))
    assert plain.object_points is None


def _peek_vlm_run(data_dir, out, steps: int) -> dict:
    return {
        "policy": "native_peek_vlm",
        "model": dict(
            image_size=32,
            encoder_channels=[16, 32],
            stem_stride=4,
            dim=64,
            heads=4,
            depth=2,
            waypoint_depth=1,
            max_paths=2,
            max_path_points=8,
            max_mask_points=16,
            valid_loss_weight=5.0,
        ),
        "train": dict(
            output_dir=str(out),
            steps=steps,
            batch_size=12,
            lr=3e-3,
            warmup_steps=5,
            progress=False,
            plot=False,
            log_every=10,
            save_every=0,
        ),
        "data": {"dirs": [str(data_dir)], "targets": "peek"},
    }


def test_peek_vlm_trained_by_train_vlm_overfits_and_feeds_the_evaluator(tmp_path):
    from topovla_ms.evaluate import MethodSpec, _Prompter
    from topovla_ms.learners.factory import load_policy
    from topovla_ms.train_vlm import train_vlm

    eps = _dataset(tmp_path / "d", episodes=1, T=6)
    torch.manual_seed(0)
    res = train_vlm(_peek_vlm_run(tmp_path / "d", tmp_path / "vlm", steps=250))
    assert sum(res.losses[-10:]) < 0.2 * sum(res.losses[:10])
    policy = load_policy(res.checkpoint, kind="vlm")  # save/load round trip through the factory
    ep = eps[0]
    rgb = torch.from_numpy(ep.rgb[: ep.length])
    paths, masks = policy.predict_peek(rgb, [ep.instruction] * ep.length)
    labels = unpack_peek(episode_peek_fields(ep, LoaderConfig(prompts="peek")))
    for t, want in enumerate(labels):
        assert len(paths[t]) == len(want.paths), t
        for got, w in zip(paths[t], want.paths):
            assert got.shape == w.shape and (got - w).abs().max() < 0.1, t
        assert masks[t].shape == want.mask_points.shape and (masks[t] - want.mask_points).abs().mean() < 0.05, t
    # the evaluator's PEEK branch: predictions drawn onto the observation the PEEK VLA sees
    prompter = _Prompter(MethodSpec("peek", vla="unused", vlm=str(res.checkpoint)), FakeTaskEnv())
    shown = prompter(FakeTaskEnv(), rgb, [ep.instruction] * ep.length, {})
    assert shown.shape == rgb.shape and shown.dtype == torch.uint8
    for t in range(ep.length):
        want = draw_peek(rgb[t], paths[t], masks[t])
        assert torch.equal(shown[t], torch.as_tensor(want))
        assert (shown[t] == 0).all(-1).float().mean() > 0.2  # the mask removed part of the scene


def test_peek_vla_batches_are_drawn_from_the_loaders_labels(tmp_path):
    from topovla_ms.learners.factory import make_config
    from topovla_ms.train_vla import build_vla_data

    eps = _dataset(tmp_path / "d", episodes=1, T=8)
    cfg = make_config(
        "native_vla",
        dict(image_size=32, encoder_channels=[16, 32], dim=64, heads=4, context_depth=1, expert_depth=1, chunk_size=4),
    )
    sampler, _, _ = build_vla_data(cfg, {"dirs": [str(tmp_path / "d")], "prompts": "peek", "stats_batches": 1}, 6, 0)
    batch = sampler.sample()
    from topovla_ms.data.loader import resize_images

    # drawn at the recorded resolution, then resized to the model's input: the evaluator's order
    for i, pr in enumerate(unpack_peek({k: batch[k] for k in PEEK_KEYS})):
        drawn = torch.as_tensor(draw_peek(eps[0].rgb[int(batch["frame_index"][i])], pr, None))
        assert torch.equal(batch["rgb"][i], resize_images(drawn[None], (32, 32))[0])


@pytest.mark.sim
def test_envs_expose_object_points_and_the_recorder_stores_them():
    import gymnasium as gym

    import topovla_ms.tasks as tasks
    from topovla_ms.data.recorder import EpisodeRecorder

    for name in ("cable_threading", "box_pickup"):  # rope_pulling's loop is its centreline as is
        env = gym.make(
            tasks.TASKS[name],
            num_envs=1,
            obs_mode="state",
            sim_backend="physx_cpu",
            reward_mode="none",
            camera_width=64,
            camera_height=48,
        )
        try:
            _, info = env.reset(seed=0)
            u = env.unwrapped
            pts = u.peek_object_points()
            assert pts.ndim == 3 and pts.shape[0] == 1 and pts.shape[1] >= u.peek_min_points
            assert torch.isfinite(pts).all() and (pts[..., 2] > -0.06).all() and (pts[..., 2] < 1.0).all()
            arms = torch.cat([u.arm_chain_points(0), u.arm_chain_points(1)], 1)
            assert torch.cdist(pts, arms.to(pts)).min() > 1e-4  # no arm link is an "object" point
            if name == "cable_threading":  # the centreline without the closure lifted through the air
                assert pts.shape[1] == u._hv_loops()[0].shape[1] - 2
                continue
            # Box Pickup: the points lie on the box's handle-to-handle midline
            centres, _ = u.handle_frames()
            assert torch.allclose(pts[0, 0], centres[0, 0], atol=1e-5) and torch.allclose(
                pts[0, -1], centres[0, 1], atol=1e-5
            )
            blank = lambda: torch.zeros(1, 48, 64, 3, dtype=torch.uint8)
            rec = EpisodeRecorder(env, task=name, record_env_states=False, render=blank)
            rec.start(info, seeds=[0])
            for _ in range(2):
                a = torch.zeros(1, 14)
                _, _, term, trunc, info = env.step(a)
                rec.step(a, info, term, trunc)
            ep = rec.finish()[0]
            assert ep.object_points.shape == (3, pts.shape[1], 3)
            fields = episode_peek_fields(ep, LoaderConfig(prompts="peek"))
            assert fields["peek_mask"].shape == (2, 16, 2)
        finally:
            env.close()
