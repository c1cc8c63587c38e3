"""Visual prompts and PEEK: projection, waypoints, rendering, text formats. Simulator-free and fast."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from topovla_ms.peek import (
    PeekLabelConfig,
    PeekPrompt,
    PeekStyle,
    draw_peek,
    draw_peek_path,
    format_peek,
    parse_peek,
    peek_labels,
    peek_mask,
    rdp_simplify,
    subtrajectory_bounds,
)
from topovla_ms.prompts import (
    DEFAULT_STYLE,
    EMPTY_WAYPOINTS_TEXT,
    Camera,
    PromptKind,
    PromptStyle,
    WaypointConfig,
    continuation_waypoints,
    correction_waypoints,
    draw_prompt,
    draw_prompts,
    format_hv,
    format_waypoints,
    pad_waypoints,
    parse_hv,
    parse_waypoints,
    project_points,
    prompt_kind_for,
    prompt_waypoints,
    render_prompt_layer,
    resample_polyline,
    unpad_waypoints,
)

H, W = 120, 160


def known_camera() -> Camera:
    """Camera at the world origin looking down +x (OpenCV: x right = -y world, y down = -z world)."""
    k = torch.tensor([[100.0, 0.0, 79.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rot = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    e = torch.cat([rot, torch.zeros(3, 1, dtype=torch.float64)], dim=1)
    return Camera(k, e, H, W)


# ---------------------------------------------------------------- projection


def test_projection_known_values_and_round_trip():
    cam = known_camera()
    pts = torch.tensor([[2.0, 0.0, 0.0], [1.0, -0.2, 0.1], [4.0, 0.5, -0.3]], dtype=torch.float64)
    proj = cam.project(pts)
    # optical axis -> principal point; (x=1, y=-0.2, z=0.1) -> u = 79.5 + 100 * 0.2, v = 59.5 - 100 * 0.1
    assert torch.allclose(proj.pixels[0], torch.tensor([79.5, 59.5], dtype=torch.float64))
    assert torch.allclose(proj.pixels[1], torch.tensor([99.5, 49.5], dtype=torch.float64))
    assert torch.allclose(proj.normalized[0], torch.tensor([0.5, 0.5], dtype=torch.float64))
    assert torch.allclose(proj.depth, pts[:, 0])
    assert proj.valid.all()
    back = cam.unproject(proj.normalized, proj.depth)
    assert torch.allclose(back, pts, atol=1e-9)


def test_projection_matches_opencv_for_a_posed_camera():
    cam = Camera.look_at((0.9, 0.3, 0.7), (0.0, 0.0, 0.1), math.radians(60), (H, W))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.3, 0.3, (50, 3))
    rot = cam.extrinsic_cv[:, :3].numpy()
    rvec, _ = cv2.Rodrigues(rot)
    ref, _ = cv2.projectPoints(pts, rvec, cam.extrinsic_cv[:, 3].numpy(), cam.intrinsic_cv.numpy(), None)
    proj = cam.project(torch.from_numpy(pts))
    assert np.allclose(proj.pixels.numpy(), ref.reshape(-1, 2), atol=1e-6)
    assert torch.allclose(cam.unproject(proj.normalized, proj.depth), torch.from_numpy(pts), atol=1e-9)


def test_projection_flags_behind_and_outside_points():
    cam = known_camera()
    pts = torch.tensor([[-1.0, 0.0, 0.0], [0.0, 0.1, 0.0], [1.0, -5.0, 0.0], [1.0, 0.0, 0.0]])
    proj = cam.project(pts)
    assert proj.in_front.tolist() == [False, False, True, True]
    assert proj.in_image.tolist() == [False, False, False, True]
    assert torch.isnan(proj.pixels[:2]).all() and torch.isnan(proj.normalized[:2]).all()
    assert proj.normalized[2, 0] > 1.0  # outside: coordinates kept, flagged, not clipped
    assert proj.pixels.dtype == torch.float32  # float32 in, float32 out


def test_projection_image_bounds_are_pixel_edges():
    cam = known_camera()
    # u = -0.5 is the left edge of pixel 0 (inside); u = W - 0.5 is the right edge of the last (outside)
    y_left = (79.5 + 0.5) / 100.0
    y_right = -(W - 0.5 - 79.5) / 100.0
    proj = cam.project(torch.tensor([[1.0, y_left, 0.0], [1.0, y_right, 0.0]], dtype=torch.float64))
    assert torch.allclose(proj.normalized[:, 0], torch.tensor([0.0, 1.0], dtype=torch.float64))
    assert proj.in_image.tolist() == [True, False]


def test_projection_broadcasts_batched_cameras():
    cam = known_camera()
    k = cam.intrinsic_cv.expand(4, 3, 3)
    e = cam.extrinsic_cv.expand(4, 3, 4).clone()
    e[:, 1, 3] = torch.arange(4, dtype=torch.float64) * 0.1  # shift each camera down by 0.1 m steps
    pts = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64).expand(4, 1, 3)
    proj = project_points(pts, k, e, (H, W))
    assert proj.pixels.shape == (4, 1, 2)
    assert torch.allclose(proj.pixels[:, 0, 1], 59.5 + 100.0 * torch.arange(4, dtype=torch.float64) * 0.1)


@pytest.mark.parametrize(
    "args",
    [
        (torch.zeros(5, 2), torch.eye(3), torch.zeros(3, 4), (H, W)),
        (torch.zeros(5, 3), torch.eye(4), torch.zeros(3, 4), (H, W)),
        (torch.zeros(5, 3), torch.eye(3), torch.zeros(3, 3), (H, W)),
        (torch.zeros(5, 3), torch.eye(3), torch.zeros(3, 4), (0, W)),
        (torch.full((5, 3), float("nan")), torch.eye(3), torch.zeros(3, 4), (H, W)),
    ],
)
def test_projection_rejects_bad_input(args):
    with pytest.raises(ValueError):
        project_points(*args)


def test_camera_from_params_accepts_env_and_episode_keys():
    cam = known_camera()
    a = Camera.from_params({"intrinsic_cv": cam.intrinsic_cv, "extrinsic_cv": cam.extrinsic_cv}, (H, W))
    b = Camera.from_params(
        {"camera_intrinsic": cam.intrinsic_cv.numpy(), "camera_extrinsic": cam.extrinsic_cv.numpy()}, (H, W)
    )
    assert torch.equal(a.intrinsic_cv, b.intrinsic_cv) and torch.equal(a.extrinsic_cv, b.extrinsic_cv)
    with pytest.raises(KeyError):
        Camera.from_params({"K": cam.intrinsic_cv}, (H, W))


# ---------------------------------------------------------------- waypoints


def test_resample_polyline_equal_arc_length_and_batched():
    pts = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    out = resample_polyline(pts, 5)
    assert torch.allclose(out, torch.tensor([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 1.0]]))
    batch = resample_polyline(torch.stack([pts, pts * 2]), 5)
    assert torch.allclose(batch[1], out * 2)
    assert torch.allclose(resample_polyline(torch.zeros(4, 2), 3), torch.zeros(3, 2))


def _world_at(cam: Camera, xy, depth=1.0) -> torch.Tensor:
    return cam.unproject(torch.tensor(xy, dtype=torch.float64), torch.full((len(xy),), depth, dtype=torch.float64))


def test_correction_waypoints_keep_the_curved_path_within_max_points():
    cam = known_camera()
    # a U-shaped path around an imaginary post, 60 samples
    s = torch.linspace(0, math.pi, 60, dtype=torch.float64)
    xy = torch.stack([0.5 + 0.3 * torch.cos(s), 0.3 + 0.4 * torch.sin(s)], dim=-1)
    traj = cam.unproject(xy, torch.full((60,), 1.5, dtype=torch.float64))
    wp = correction_waypoints(traj, cam, WaypointConfig(max_points=8))
    assert wp.shape == (8, 2) and wp.dtype == torch.float32
    assert torch.allclose(wp[0], xy[0].float(), atol=1e-5) and torch.allclose(wp[-1], xy[-1].float(), atol=1e-5)
    # curved: the middle waypoint is far from the chord between the ends
    assert float(wp[:, 1].max()) > 0.65
    seg = (wp[1:] - wp[:-1]).norm(dim=-1)
    assert float(seg.max() / seg.min()) < 1.1  # evenly spread in image arc length


def test_correction_waypoints_out_of_image_policy_and_degenerate_paths():
    cam = known_camera()
    traj = _world_at(cam, [[0.5, 0.5], [0.9, 0.5], [1.3, 0.5]])
    clipped = correction_waypoints(traj, cam, WaypointConfig(out_of_image="clip"))
    assert float(clipped[:, 0].max()) == 1.0 and clipped.shape[0] == 3
    dropped = correction_waypoints(traj, cam, WaypointConfig(out_of_image="drop"))
    assert dropped.shape[0] == 2 and float(dropped[:, 0].max()) < 1.0
    behind = torch.tensor([[-1.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    assert correction_waypoints(behind, cam).shape == (0, 2)
    still = correction_waypoints(_world_at(cam, [[0.4, 0.4]] * 5), cam)
    assert still.shape == (1, 2)


def test_continuation_and_nominal_waypoints():
    cam = known_camera()
    ee, goal = _world_at(cam, [[0.2, 0.8], [0.7, 0.3]])
    wp = continuation_waypoints(ee, goal, cam)
    assert torch.allclose(wp, torch.tensor([[0.2, 0.8], [0.7, 0.3]]), atol=1e-6)
    dense = prompt_waypoints(PromptKind.CONTINUATION, cam, ee[None], goal, WaypointConfig(continuation_points=4))
    assert dense.shape == (4, 2)
    assert prompt_waypoints(PromptKind.NONE, cam).shape == (0, 2)
    with pytest.raises(ValueError):
        prompt_waypoints(PromptKind.CONTINUATION, cam, ee[None])
    assert prompt_kind_for(torch.tensor([0, 1, -1]), torch.tensor([1, 1, 1])).tolist() == [1, 2, 1]


def test_pad_unpad_round_trip_and_validation():
    seqs = [torch.rand(3, 2), torch.zeros(0, 2), torch.rand(8, 2)]
    w, n = pad_waypoints(seqs, 8)
    assert w.shape == (3, 8, 2) and n.tolist() == [3, 0, 8]
    assert all(torch.equal(a, b) for a, b in zip(unpad_waypoints(w, n), seqs))
    with pytest.raises(ValueError):
        pad_waypoints([torch.rand(9, 2)], 8)
    with pytest.raises(ValueError):
        pad_waypoints([torch.tensor([[0.5, 1.5]])], 8)
    with pytest.raises(ValueError):
        pad_waypoints([torch.tensor([[0.5, float("nan")]])], 8)


# ---------------------------------------------------------------- rendering


def _blended(color, alpha, background=0):
    return np.rint(np.array(color, np.float32) * alpha + background * (1 - alpha)).astype(np.uint8)


@pytest.mark.parametrize("kind", [PromptKind.CORRECTION, PromptKind.CONTINUATION])
def test_arrow_pixels_lie_on_the_waypoints_in_the_kind_colour(kind):
    img = np.zeros((H, W, 3), np.uint8)
    wp = torch.tensor([[0.1, 0.2], [0.5, 0.2], [0.5, 0.8]])  # right, then down; head points down
    out = draw_prompt(img, wp, kind)
    want = _blended(DEFAULT_STYLE.color(kind), DEFAULT_STYLE.alpha)
    px = lambda x, y: out[int(round(y * H - 0.5)), int(round(x * W - 0.5))]
    for x, y in [(0.1, 0.2), (0.3, 0.2), (0.5, 0.2), (0.5, 0.5)]:  # on the polyline, fully covered
        assert np.array_equal(px(x, y), want), (x, y, px(x, y))
    # the arrowhead: just behind the tip, wider than the line
    lw = DEFAULT_STYLE.line_px(H, W)
    head_row = int(round(0.8 * H - 0.5 - 0.4 * DEFAULT_STYLE.arrow_px(H, W)))
    covered = np.flatnonzero(out[head_row].any(axis=-1))
    assert covered.size > 2 * lw and np.array_equal(out[head_row, int(round(0.5 * W - 0.5))], want)
    # nothing drawn away from the path, and only the kind's hue anywhere
    assert not out[int(0.7 * H), int(0.15 * W)].any() and not out[int(0.5 * H), int(0.9 * W)].any()
    drawn = out[out.any(axis=-1)].astype(np.int32)
    hue = np.array(DEFAULT_STYLE.color(kind)) > 0
    assert not drawn[:, ~hue].any()


def test_arrow_is_alpha_blended_over_the_image():
    img = np.full((H, W, 3), 100, np.uint8)
    out = draw_prompt(img, torch.tensor([[0.1, 0.5], [0.9, 0.5]]), PromptKind.CORRECTION)
    want = _blended(DEFAULT_STYLE.correction_color, DEFAULT_STYLE.alpha, 100)
    assert np.array_equal(out[int(round(0.5 * H - 0.5)), int(round(0.5 * W - 0.5))], want)
    assert np.array_equal(out[5, 5], img[5, 5])


def test_empty_waypoints_leave_the_image_byte_identical():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    for kind in PromptKind:
        out = draw_prompt(img, torch.zeros(0, 2), kind)
        assert out is not img and out.tobytes() == img.tobytes()
    timg = torch.from_numpy(img)
    tout = draw_prompt(timg, torch.zeros(0, 2), PromptKind.CORRECTION)
    assert isinstance(tout, torch.Tensor) and torch.equal(tout, timg)


def test_draw_prompts_batched_matches_single_and_is_deterministic():
    rng = np.random.default_rng(2)
    imgs = torch.from_numpy(rng.integers(0, 256, (3, H, W, 3), dtype=np.uint8))
    seqs = [
        torch.tensor([[0.2, 0.2], [0.8, 0.6]]),
        torch.zeros(0, 2),
        torch.tensor([[0.7, 0.7], [0.3, 0.5], [0.2, 0.1]]),
    ]
    w, n = pad_waypoints(seqs, 8)
    kinds = torch.tensor([1, 0, 2])
    out = draw_prompts(imgs, w, n, kinds)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.uint8 and out.shape == imgs.shape
    for i in range(3):
        assert torch.equal(out[i], draw_prompt(imgs[i], seqs[i], int(kinds[i])))
    assert torch.equal(out[1], imgs[1])
    assert torch.equal(out, draw_prompts(imgs, w, n, kinds))
    with pytest.raises(ValueError):  # nominal frame with waypoints: inconsistent data
        draw_prompts(imgs, w, n, torch.tensor([0, 0, 2]))


def test_line_width_and_arrow_scale_with_resolution():
    def thickness(h, w):
        layer = render_prompt_layer((h, w), torch.tensor([[0.1, 0.5], [0.9, 0.5]]), PromptKind.CORRECTION)
        return int((layer[:, w // 3, 3] >= 128).sum())

    # cv2 adds about a pixel of anti-aliased fringe per side, so compare at resolutions where it is small
    small, large = thickness(448, 448), thickness(896, 896)
    assert 1.5 <= large / small <= 2.5
    assert DEFAULT_STYLE.line_px(896, 896) == 2 * DEFAULT_STYLE.line_px(448, 448) + 1  # round(10.75), round(5.38)
    assert DEFAULT_STYLE.arrow_px(896, 896) == pytest.approx(2 * DEFAULT_STYLE.arrow_px(448, 448))
    big = PromptStyle(line_width=0.03)
    assert big.line_px(224, 224) > DEFAULT_STYLE.line_px(224, 224)


def test_saved_styles_load_through_the_config_loader():
    """A style saved beside a dataset or checkpoint (JSON: tuples become lists) reads back as the same
    style through `config.build`, and a stray key is refused, naming it."""
    import json

    from topovla_ms.config import ConfigError, build, to_dict

    for style in (PromptStyle(correction_color=(1, 2, 3), alpha=0.5), PeekStyle(path_color_end=(200, 0, 0))):
        saved = json.loads(json.dumps(to_dict(style)))
        assert isinstance(saved[next(iter(saved))], list)
        assert build(type(style), saved) == style and build(type(style), {}) == type(style)()
    assert build(PromptStyle, {"alpha": 1}).alpha == 1.0
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\]"):
        build(PromptStyle, {"colour": [0, 0, 0]})
    with pytest.raises(ConfigError, match="correction_color: expected 3 items"):
        build(PromptStyle, {"correction_color": [0, 0]})
    with pytest.raises(ConfigError, match="mask_shape must be 'square' or 'disk'"):
        build(PeekStyle, {"mask_shape": "star"})
    from topovla_ms.data.loader import LoaderConfig

    saved = to_dict(LoaderConfig(peek_style=PeekStyle(line_width=0.02)))  # train_config.json's `data` section
    assert build(LoaderConfig, saved).peek_style == PeekStyle(line_width=0.02)
    assert LoaderConfig(peek_style=saved["peek_style"]).peek_style == PeekStyle(line_width=0.02)


def test_render_rejects_bad_input():
    img = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError):
        draw_prompt(img.astype(np.float32), torch.tensor([[0.1, 0.1], [0.2, 0.2]]), 1)
    with pytest.raises(ValueError):
        draw_prompt(img[..., :2], torch.tensor([[0.1, 0.1], [0.2, 0.2]]), 1)
    with pytest.raises(ValueError):
        draw_prompt(img, torch.tensor([[0.1, 0.1], [0.2, 0.2]]), 0)
    with pytest.raises(ValueError):
        draw_prompt(img, torch.tensor([[0.1, 0.1], [0.2, 7.0]]), 1)
    with pytest.raises(ValueError):
        PromptStyle(correction_color=(0, 300, 0))


# ---------------------------------------------------------------- text formats

_ALPHABET = list("<wp>/()0123456789,.-+ \n\thv") + ["<wp>", "</wp>", "<hv>", "</hv>", "(", ")", ",", "999", "1000"]


def _fuzz_texts(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    valid = [
        format_waypoints(torch.rand(int(k), 2, generator=torch.Generator().manual_seed(int(k)))) for k in range(1, 6)
    ]
    for i in range(n):
        r = i % 4
        if r == 0:
            yield "".join(rng.choice(_ALPHABET, size=int(rng.integers(0, 40))))
        elif r == 1:
            yield bytes(rng.integers(0, 256, size=int(rng.integers(0, 60)), dtype=np.uint8))
        elif r == 2:  # mutate a valid string: delete / insert / replace a character
            s = list(valid[i % len(valid)])
            for _ in range(int(rng.integers(1, 4))):
                j = int(rng.integers(0, len(s)))
                op = rng.integers(0, 3)
                if op == 0 and len(s) > 1:
                    del s[j]
                elif op == 1:
                    s.insert(j, str(rng.choice(_ALPHABET)))
                else:
                    s[j] = str(rng.choice(_ALPHABET))
            yield "".join(s)
        else:
            yield "".join(chr(int(c)) for c in rng.integers(0, 0x2FFF, size=int(rng.integers(0, 30))))
    yield from (
        None,
        12,
        3.5,
        ["<wp>"],
        "<wp>" + "9" * 5000 + "</wp>",
        "<wp>" + "(1,2)," * 5000 + "</wp>",
        "x" * 200_000,
    )


def test_waypoint_text_round_trip():
    w = torch.tensor([[0.0, 0.9999], [0.5, 0.25], [0.1234, 0.98765]])
    text = format_waypoints(w)
    assert text == "<wp>(0,999),(500,250),(123,987)</wp>"
    back, reason = parse_waypoints(text)
    assert reason is None and back.shape == (3, 2) and (back - w).abs().max() <= 1e-3
    assert format_waypoints(torch.zeros(0, 2)) == EMPTY_WAYPOINTS_TEXT
    empty, reason = parse_waypoints("Sure! <wp> </wp> done")
    assert reason is None and empty.shape == (0, 2)
    spaced, reason = parse_waypoints("answer:<wp>( 10 , 20 ),\n(30,40)</wp>")
    assert reason is None and spaced.shape == (2, 2)


@pytest.mark.parametrize(
    "text,fragment",
    [
        ("(1,2),(3,4)", "no <wp>"),
        ("<wp>(1,2),(3,4)", "unterminated"),
        ("<wp>(1,2)(3,4)</wp>", "malformed"),
        ("<wp>(1,2),,(3,4)</wp>", "malformed"),
        ("<wp>(1,2,3)</wp>", "malformed"),
        ("<wp>(1000,2)</wp>", "outside"),
        ("<wp>(-1,2)</wp>", "outside"),
        ("<wp>" + ",".join(["(1,2)"] * 65) + "</wp>", "more than"),
        (b"\xff\xfe<wp>", "unterminated"),
        (None, "expected text"),
    ],
)
def test_waypoint_parser_gives_reasons(text, fragment):
    w, reason = parse_waypoints(text)
    assert w.shape == (0, 2) and reason is not None and fragment in reason


def test_parsers_fuzzed_never_raise():
    n_ok = 0
    for text in _fuzz_texts(1500):
        w, reason = parse_waypoints(text)
        assert isinstance(w, torch.Tensor) and w.ndim == 2 and w.shape[1] == 2 and w.dtype == torch.float32
        assert bool(((w >= 0) & (w <= 1)).all())
        assert reason is None or (isinstance(reason, str) and w.shape[0] == 0)
        n_ok += reason is None
        hv, hv_reason = parse_hv(text)
        assert (hv is None) != (hv_reason is None) and (hv is None or isinstance(hv, int))
        prompt, peek_reason = parse_peek(text)
        assert isinstance(prompt, PeekPrompt) and (peek_reason is None or isinstance(peek_reason, str))
    assert n_ok > 0  # the mutations leave some strings valid: the fuzzer reaches the success path


def test_hv_text_round_trip_and_reasons():
    for h in (-2, -1, 0, 1, 3):
        assert parse_hv(format_hv(h)) == (h, None)
    assert format_hv(torch.tensor(1)) == "<hv>1</hv>"
    assert parse_hv("The signature is <hv> -1 </hv>.")[0] == -1
    assert parse_hv("1")[0] is None and "no <hv>" in parse_hv("1")[1]
    assert parse_hv("<hv>500</hv>")[0] is None
    with pytest.raises(ValueError):
        format_hv(0.5)


# ---------------------------------------------------------------- PEEK


def test_peek_mask_keeps_point_regions_and_blacks_out_the_rest():
    rng = np.random.default_rng(3)
    img = rng.integers(1, 256, (H, W, 3), dtype=np.uint8)  # no black pixels to begin with
    pts = torch.tensor([[0.25, 0.25], [0.75, 0.6]])
    style = PeekStyle(mask_half_size=0.1)
    out = peek_mask(img, pts, style=style)
    r = style.mask_px(H, W)
    kept = out.any(axis=-1)
    for x, y in pts.tolist():
        cx, cy = int(round(x * W - 0.5)), int(round(y * H - 0.5))
        box = (slice(cy - r, cy + r), slice(cx - r, cx + r))
        assert np.array_equal(out[box], img[box])  # the region around each point is untouched
    assert kept.sum() == 2 * (2 * r) ** 2  # and nothing else survives
    assert not out[5, W - 5].any() and not out[H - 5, 5].any()
    assert np.array_equal(peek_mask(img, torch.zeros(0, 2)), img)  # no points: kept by default
    assert not peek_mask(img, torch.zeros(0, 2), style=PeekStyle(empty_mask="black")).any()
    disk = peek_mask(img, pts[:1], style=PeekStyle(mask_half_size=0.1, mask_shape="disk"))
    assert 0.7 * math.pi * r * r < disk.any(axis=-1).sum() < 1.3 * math.pi * r * r


def test_draw_peek_path_gradient_along_time_and_mask_includes_path():
    img = np.full((H, W, 3), 200, np.uint8)
    path = torch.tensor([[0.1, 0.5], [0.5, 0.5], [0.9, 0.5]])
    out = draw_peek_path(img, path, PeekStyle(rdp_tolerance=0.0))
    row = out[int(round(0.5 * H - 0.5))]
    reds = row[int(0.12 * W) : int(0.88 * W), 0].astype(int)
    assert not row[int(0.12 * W) : int(0.88 * W), 1:].any()  # pure red, drawn opaque over the grey
    assert reds[0] < 80 and reds[-1] > 240 and (np.diff(reds) >= 0).all()  # dark -> bright along time
    straight = draw_peek_path(img, torch.tensor([[0.1, 0.3], [0.9, 0.3]]))[int(round(0.3 * H - 0.5))]
    assert straight[int(0.15 * W), 0] < 100 and straight[int(0.85 * W), 0] > 220  # a 2-point path still shows direction
    both = draw_peek(img, path, torch.tensor([[0.5, 0.1]]))
    assert both[int(round(0.1 * H - 0.5)), int(round(0.5 * W - 0.5))].tolist() == [200, 200, 200]  # mask point kept
    assert both[int(round(0.5 * H - 0.5)), int(round(0.5 * W - 0.5))][0] > 0  # path drawn
    assert not both[int(0.3 * H), int(0.8 * W)].any() and not both[H - 3, W - 3].any()  # elsewhere black
    # the path's own neighbourhood survives masking (PEEK adds path points to the masking points)
    near_path = both[int(round(0.5 * H - 0.5)) - 6, int(round(0.9 * W - 0.5))]
    assert near_path.tolist() == [200, 200, 200]
    t_out = draw_peek(torch.from_numpy(img), [path, path.flip(0)], torch.zeros(0, 2))
    assert isinstance(t_out, torch.Tensor)


def test_rdp_simplify_removes_collinear_points():
    pts = torch.tensor([[0.0, 0.0], [1.0, 0.001], [2.0, 0.0], [2.0, 1.0]])
    assert torch.allclose(rdp_simplify(pts, 0.01), torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]]))


def test_subtrajectory_bounds_split_at_gripper_events():
    g = torch.tensor([[0, 0], [0, 0], [1, 0], [1, 0], [1, 1], [0, 1]], dtype=torch.bool)
    assert subtrajectory_bounds(g) == [(0, 1), (2, 3), (4, 4), (5, 5)]
    assert subtrajectory_bounds(torch.zeros(4)) == [(0, 3)]


def test_peek_labels_follow_the_automatic_recipe():
    cam = known_camera()
    T = 20
    s = torch.linspace(0, 1, T, dtype=torch.float64)
    left = _world_at(cam, torch.stack([0.2 + 0.3 * s, 0.3 + 0 * s], -1).tolist(), 1.0)  # reaches right, frames 0..19
    right = _world_at(cam, [[0.8, 0.8]] * T, 1.0)  # parked arm
    ee = torch.stack([left, right], dim=1)
    box = _world_at(cam, [[0.6, 0.6]] * 10 + [[0.6, 0.6 - 0.02 * i] for i in range(10)], 1.0)  # lifted after frame 10
    post = _world_at(cam, [[0.4, 0.7]] * T, 1.0)  # static rack post
    objs = torch.stack([box, post], dim=1)
    grip = torch.zeros(T, 2, dtype=torch.bool)
    grip[10:, 0] = True  # left gripper closes at frame 10

    sub = PeekLabelConfig(scope="subtrajectory")
    early = peek_labels(ee, objs, cam, t=2, gripper_closed=grip, cfg=sub)
    assert early.arms == (0,)  # only the moving arm gets a path
    assert torch.allclose(early.paths[0][0], torch.tensor([0.2 + 0.3 * s[2].item(), 0.3]).float(), atol=1e-5)
    assert torch.allclose(early.paths[0][-1], torch.tensor([0.2 + 0.3 * s[9].item(), 0.3]).float(), atol=1e-5)
    assert early.mask_points.shape == (1, 2)  # box and post static before the grasp: only the gripper

    late = peek_labels(ee, objs, cam, t=12, gripper_closed=grip, cfg=sub)
    assert torch.allclose(late.paths[0][-1], torch.tensor([0.5, 0.3]).float(), atol=1e-5)
    mp = late.mask_points
    assert mp.shape[0] == 2
    assert (mp - torch.tensor([0.6, 0.6 - 0.02 * 2])).norm(dim=-1).min() < 1e-4  # the moved box, at time t
    assert (mp - torch.tensor([0.4, 0.7])).norm(dim=-1).min() > 0.1  # the post is never a masking point
    assert (mp - torch.tensor([0.8, 0.8])).norm(dim=-1).min() > 0.1  # nor the parked arm

    whole = peek_labels(ee, objs, cam, t=2, gripper_closed=grip)  # default: motion over the episode
    assert whole.mask_points.shape[0] == 2  # the box moves later in the episode
    with pytest.raises(ValueError):
        peek_labels(ee, objs, cam, t=T)
    with pytest.raises(ValueError):
        peek_labels(ee, objs[:5], cam)


def test_peek_text_round_trip():
    prompt = PeekPrompt(paths=(torch.tensor([[0.61, 0.5], [0.48, 0.45]]),), mask_points=torch.tensor([[0.3, 0.2]]))
    text = format_peek(prompt)
    assert text == "TRAJECTORY: <ans>[(0.61, 0.50), (0.48, 0.45)]</ans> MASK: <ans>[(0.30, 0.20)]</ans>"
    back, reason = parse_peek(text)
    assert (
        reason is None
        and torch.allclose(back.paths[0], prompt.paths[0])
        and torch.allclose(back.mask_points, prompt.mask_points)
    )
    two = PeekPrompt(
        paths=(torch.tensor([[0.1, 0.1], [0.2, 0.2]]), torch.tensor([[0.9, 0.9], [0.8, 0.8]])),
        mask_points=torch.zeros(0, 2),
    )
    back2, reason = parse_peek(format_peek(two))
    assert reason is None and len(back2.paths) == 2 and back2.mask_points.shape == (0, 2)
    bad, reason = parse_peek("TRAJECTORY: <ans>[(0.1, 0.2) (0.3, 0.4)]</ans> MASK: <ans>[]</ans>")
    assert reason is not None and bad.paths == ()


def test_episode_waypoints_follow_the_remaining_path():
    from topovla_ms.prompts import episode_waypoints

    cam = known_camera()
    traj = _world_at(cam, [[0.2, 0.2], [0.5, 0.2], [0.5, 0.6], [0.8, 0.6]], 1.2)
    w, n = episode_waypoints(PromptKind.CORRECTION, traj, cam)
    assert w.shape == (4, 8, 2) and n.tolist() == [4, 3, 2, 1]
    assert torch.allclose(w[1, 0], torch.tensor([0.5, 0.2]), atol=1e-5)  # frame 1 starts at its own EE position
    assert torch.allclose(w[1, n[1] - 1], torch.tensor([0.8, 0.6]), atol=1e-5)
    goal = _world_at(cam, [[0.9, 0.9]], 1.2)[0]
    wc, nc = episode_waypoints(PromptKind.CONTINUATION, traj, cam, goal)
    assert nc.tolist() == [2, 2, 2, 2] and torch.allclose(wc[:, 1], torch.tensor([0.9, 0.9]).expand(4, 2), atol=1e-5)
    wn, nn = episode_waypoints(PromptKind.NONE, traj, cam)
    assert nn.sum() == 0 and not wn.any()
    with pytest.raises(ValueError):
        episode_waypoints(PromptKind.CONTINUATION, traj, cam)


def test_peek_pack_unpack_and_batch_drawing():
    from topovla_ms.peek import draw_peek_batch, pack_peek, unpack_peek

    a = PeekPrompt(paths=(torch.tensor([[0.1, 0.1], [0.3, 0.4]]),), mask_points=torch.tensor([[0.5, 0.5]]))
    b = PeekPrompt(paths=(), mask_points=torch.zeros(0, 2))
    packed = pack_peek([a, b])
    assert packed["peek_paths"].shape == (2, 2, 8, 2) and packed["peek_mask_len"].tolist() == [1, 0]
    back = unpack_peek(packed)
    assert torch.equal(back[0].paths[0], a.paths[0]) and back[1].paths == () and back[1].mask_points.shape == (0, 2)
    imgs = torch.full((2, H, W, 3), 90, dtype=torch.uint8)
    out = draw_peek_batch(imgs, packed)
    assert torch.equal(out[0], draw_peek(imgs[0], a, None)) and torch.equal(out[1], imgs[1])
    with pytest.raises(ValueError):
        pack_peek([PeekPrompt(paths=(torch.rand(9, 2),), mask_points=torch.zeros(0, 2))])
    with pytest.raises(KeyError):
        unpack_peek({"peek_paths": packed["peek_paths"]})


def test_question_texts_and_one_way_prompt_layering():
    import ast
    import inspect

    from topovla_ms import peek, prompts, raster
    from topovla_ms.data import format as fmt
    from topovla_ms.data import loader
    from topovla_ms.learners import sources
    from topovla_ms.learners.vlm import modeling_native

    assert "<hv>integer</hv>" in prompts.hv_question("lift the box")
    q = prompts.waypoint_question("lift the box", hv=1, h_star=0)
    assert "h^v = 1" in q and "h^v* = 0" in q and "<wp></wp>" in q and "lift the box" in q
    assert "TRAJECTORY:" in peek.peek_question("lift the box")

    def imported(mod) -> set[str]:
        names = set()
        for node in ast.walk(ast.parse(inspect.getsource(mod))):
            if isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module)
                names.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
        return names

    # raster <- prompts <- peek: no module imports one above it, and no private name crosses a module
    assert not {n for n in imported(prompts) if "peek" in n}
    assert not {n for n in imported(raster) if n.startswith("topovla_ms")}
    assert not {
        n for n in imported(peek) if n.startswith("topovla_ms.prompts.") and n.rsplit(".", 1)[1].startswith("_")
    }
    assert not hasattr(prompts, "__getattr__") and not hasattr(prompts, "draw_peek")
    # one PEEK_KEYS (pack_peek's fields) and one prompt-kind enum
    packed = peek.pack_peek([peek.PeekPrompt((), torch.zeros(0, 2))])
    assert tuple(packed) == peek.PEEK_KEYS
    assert sources.PEEK_KEYS is modeling_native.PEEK_KEYS is peek.PEEK_KEYS
    assert getattr(loader, "PEEK_KEYS", peek.PEEK_KEYS) is peek.PEEK_KEYS
    root = Path(peek.__file__).resolve().parents[1]  # the checkout: topovla_ms/ beside tasks/, learners/
    files = [f for d in ("topovla_ms", "tasks", "planning", "learners") for f in (root / d).rglob("*.py")]
    assert [f.name for f in files if "PEEK_KEYS = " in f.read_text()] == ["peek.py"]
    assert fmt.PROMPT_KINDS == {k.name.lower(): int(k) for k in prompts.PromptKind}


def test_gallery_from_recorded_data_draws_the_stored_prompts(tmp_path):
    """The correction / continuation panels are recorded frames with their stored waypoints, drawn by the
    training loader's function (pixel-identical to what the VLA is trained on)."""
    import argparse
    import re

    from _learner_synthetic import write_dataset

    from topovla_ms import gallery
    from topovla_ms.data.format import Dataset

    data = write_dataset(tmp_path / "d", episodes=3, T=12, image_size=(48, 64), object_points=6)
    parser = argparse.ArgumentParser()
    gallery.add_arguments(parser)
    out = tmp_path / "g"
    args = parser.parse_args(["--out", str(out), "--data", str(data), "--tasks", "box_pickup", "--scale", "1"])
    assert gallery.run(args) == 0
    assert sorted(p.name for p in out.glob("*.png")) == [
        "box_pickup_continuation.png",
        "box_pickup_correction.png",
        "box_pickup_peek.png",
    ]
    ds = Dataset(data)
    rec = next(r for r in ds.stored(sources=("correction",)))
    ep = ds.read(rec)
    L = int(ep.waypoints_len[0])
    want = draw_prompt(ep.rgb[0], torch.from_numpy(ep.waypoints[0, :L].copy()), int(ep.prompt_kind[0]))
    got = cv2.imread(str(out / "box_pickup_correction.png"))[..., ::-1]
    assert np.array_equal(got[28:, 64 + 4 :], want) and np.array_equal(got[28:, :64], ep.rgb[0])
    index = (out / "index.md").read_text()
    assert index.startswith("# Prompt gallery\n") and "## box_pickup (recorded data)" in index and rec.file in index
    assert "No " not in index  # every kind is in the data
    (wp,) = [t for t in re.findall(r"Target: `(<wp>.*?</wp>)`", index)][:1]
    assert parse_waypoints(wp)[0].shape[0] == L
    peeks = re.findall(r"Target: `(TRAJECTORY:.*?)`", index)
    assert len(peeks) == 1 and parse_peek(peeks[0])[1] is None
    with pytest.raises(FileNotFoundError, match="no manifest"):
        gallery.data_panels([tmp_path / "nothing"])


def _two_task_data(root):
    """A dataset with every kind for one task and only nominal episodes (no object points) for another."""
    from topovla_ms.data.format import DatasetWriter
    from topovla_ms.data.synthetic import synthetic_episode

    w = DatasetWriter(root, {"seed": 0})
    eps = [("box_pickup", s, 6) for s in ("nominal", "correction", "continuation")] + [("rope_pulling", "nominal", 0)]
    for i, (task, source, k) in enumerate(eps):
        w.add(
            synthetic_episode(12, seed=i, source=source, task=task, with_env_states=False, object_points=k),
            index=i,
        )
    return root


def test_gallery_defaults_to_the_tasks_in_the_data_and_says_which_kinds_are_missing(tmp_path, capsys):
    from topovla_ms.cli import main

    data = _two_task_data(tmp_path / "d")
    out = tmp_path / "g"
    assert main(["gallery", "--data", str(data), "--out", str(out), "--scale", "1"]) == 0
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == [f"box_pickup_{k}.png" for k in ("continuation", "correction", "peek")]
    index = (out / "index.md").read_text()
    sections = index.split("\n## ")
    assert [s.split("\n", 1)[0] for s in sections[1:]] == ["box_pickup (recorded data)", "rope_pulling (recorded data)"]
    assert "No " not in sections[1]
    for kind in ("correction", "continuation", "peek"):
        assert f"No {kind} panel: the data holds no " in sections[2], kind
    assert sections[2].count("of this task.") == 3

    # a requested task the data does not hold: one line naming it, nothing written
    capsys.readouterr()
    out2 = tmp_path / "g2"
    assert main(["gallery", "--data", str(data), "--out", str(out2), "--tasks", "cable_threading"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "tasks: no episode of ['cable_threading']" in err[0], err
    assert "box_pickup" in err[0] and not out2.exists()
    # a name that is no task at all is a config error at load
    assert main(["gallery", "--data", str(data), "--out", str(out2), "--tasks", "box_pikcup"]) == 2
    err = capsys.readouterr().err
    assert "tasks: unknown task(s) ['box_pikcup']" in err and not out2.exists()
