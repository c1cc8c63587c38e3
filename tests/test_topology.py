"""Linking numbers, segment distances, h^v validity and virtual loops (no simulator needed)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from topovla_ms.hv_demo import circle, example_pairs, torus_curve, torus_link, whitehead_link
from topovla_ms.topology import (
    HvResult,
    VirtualLoop,
    gauss_integral_quadrature,
    hv_signature,
    linking_number,
    min_segment_distance,
)

F64 = torch.float64


def _hopf(n=48):
    return circle(n), circle(n, centre=(1.0, 0.0, 0.0), plane="xz")


# ---------------------------------------------------------------------------------------------- classics


def test_hopf_link_is_minus_one_and_orientation_flips_sign():
    a, b = _hopf()
    assert linking_number(a, b).item() == pytest.approx(-1.0, abs=1e-12)
    assert linking_number(a.flip(0), b).item() == pytest.approx(1.0, abs=1e-12)
    assert linking_number(a, b.flip(0)).item() == pytest.approx(1.0, abs=1e-12)
    assert linking_number(a.flip(0), b.flip(0)).item() == pytest.approx(-1.0, abs=1e-12)


def test_unlinked_circles_are_zero():
    a = circle(40)
    for centre in [(3.0, 0.0, 0.0), (0.0, 0.0, 0.5), (0.2, 0.1, 2.0)]:
        b = circle(40, radius=0.7, centre=centre, plane="xz")
        assert abs(linking_number(a, b).item()) < 1e-12
    # concentric coplanar circles (no crossing in any projection along z)
    assert abs(linking_number(a, circle(40, radius=0.5)).item()) < 1e-12


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_torus_links_t2_2k(k):
    a, b = torus_link(64 * k, k)
    lk = linking_number(a, b).item()
    assert lk == pytest.approx(-k, abs=1e-9)
    assert linking_number(a.flip(0), b).item() == pytest.approx(k, abs=1e-9)


def test_whitehead_link_is_zero_but_close_to_each_other():
    a, b = whitehead_link(96)
    assert abs(linking_number(a, b).item()) < 1e-10
    assert min_segment_distance(a, b).item() > 0.2  # genuinely interleaved, not far apart


def test_threaded_twice_is_two():
    ring = circle(64, radius=2.0)
    coil = torus_curve(96, 2, 0.0, big_r=2.0, small_r=0.5)
    assert linking_number(coil, ring).item() == pytest.approx(-2.0, abs=1e-10)
    coil3 = torus_curve(128, 3, 0.0, big_r=2.0, small_r=0.5)
    assert linking_number(coil3, ring).item() == pytest.approx(-3.0, abs=1e-10)


def test_bundled_examples_match_expected_values():
    for name, p in example_pairs(48).items():
        assert linking_number(p.a, p.b).item() == pytest.approx(p.expected, abs=1e-9), name


def test_swap_symmetry():
    for p in example_pairs(40).values():
        assert linking_number(p.a, p.b).item() == pytest.approx(linking_number(p.b, p.a).item(), abs=1e-12)


# ------------------------------------------------------------------------------------------ references


def test_agrees_with_quadrature_on_random_tangled_polygons():
    """Random 6- and 7-gons with crossings in every projection: exact sum == quadrature."""
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        a = torch.randn(7, 3, generator=g, dtype=F64)
        b = torch.randn(6, 3, generator=g, dtype=F64) + 0.3
        if min_segment_distance(a, b).item() < 0.05:
            continue
        exact = linking_number(a, b).item()
        quad = gauss_integral_quadrature(a, b, nodes=48).item()
        assert exact == pytest.approx(quad, abs=2e-4)
        assert abs(exact - round(exact)) < 1e-9  # closed polylines always give an integer


def test_quadrature_matches_exact_on_examples():
    for name, p in example_pairs(32).items():
        q = gauss_integral_quadrature(p.a, p.b, nodes=6).item()
        assert q == pytest.approx(p.expected, abs=1e-3), name


# ------------------------------------------------------------------------------------------ invariance


def _smooth_field(x, g, amp):
    """A random smooth displacement with Lipschitz constant < amp * |W| (an ambient isotopy if < 1)."""
    W = torch.randn(3, 3, generator=g, dtype=F64)
    phi = torch.rand(3, generator=g, dtype=F64) * 2 * math.pi
    v = torch.randn(3, 3, generator=g, dtype=F64)
    return x + amp * torch.sin(x @ W.T + phi) @ v.T


def test_invariant_under_random_smooth_deformations_and_rigid_motions():
    g = torch.Generator().manual_seed(1)
    for p in example_pairs(64).values():
        for _ in range(4):
            # amp * ||W|| * ||v|| well below 1 keeps x -> x + f(x) a diffeomorphism along the whole path
            a2, b2 = _smooth_field(p.a, g, 0.03), _smooth_field(p.b, g, 0.03)
            q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=F64))
            q = q * torch.sign(torch.linalg.det(q))  # proper rotation
            s = 0.1 + 3 * torch.rand((), generator=g, dtype=F64)
            t = torch.randn(3, generator=g, dtype=F64) * 10
            a3, b3 = s * a2 @ q.T + t, s * b2 @ q.T + t
            assert linking_number(a3, b3).item() == pytest.approx(p.expected, abs=1e-8)


def test_mirror_flips_sign():
    a, b = torus_link(96, 2)
    m = torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    assert linking_number(a * m, b * m).item() == pytest.approx(2.0, abs=1e-9)


def test_far_from_origin_keeps_accuracy():
    a, b = _hopf(64)
    off = torch.tensor([1e4, -2e4, 3e4], dtype=F64)
    assert linking_number(a + off, b + off).item() == pytest.approx(-1.0, abs=1e-8)


# -------------------------------------------------------------------------------------- batching/shape


def test_batch_and_broadcast_equal_unbatched():
    g = torch.Generator().manual_seed(2)
    pairs = list(example_pairs(32).values())
    A = torch.stack([_smooth_field(p.a, g, 0.02) for p in pairs])  # [5, 32, 3]
    Bs = torch.stack([p.b for p in pairs])
    batched = linking_number(A, Bs)
    assert batched.shape == (5,)
    for i in range(5):
        assert batched[i].item() == pytest.approx(linking_number(A[i], Bs[i]).item(), abs=1e-12)
    # one obstacle shared by all envs, and 2-D leading dims broadcasting against each other
    ring = pairs[0].b
    shared = linking_number(A, ring)
    assert shared.shape == (5,)
    for i in range(5):
        assert shared[i].item() == pytest.approx(linking_number(A[i], ring).item(), abs=1e-12)
    one_loop = linking_number(A[0], Bs)  # one loop against per-env obstacles
    for j in range(5):
        assert one_loop[j].item() == pytest.approx(linking_number(A[0], Bs[j]).item(), abs=1e-12)
    grid = linking_number(A[:, None], Bs[None])  # [5, 5]
    assert grid.shape == (5, 5)
    for i in range(5):
        for j in range(5):
            assert grid[i, j].item() == pytest.approx(linking_number(A[i], Bs[j]).item(), abs=1e-12)
    assert linking_number(A[0], Bs[0]).shape == ()


@pytest.mark.parametrize("chunk_pairs", [1, 7, 100, 32 * 32, 3 * 32 * 32 + 5])
def test_chunking_gives_identical_results(chunk_pairs):
    g = torch.Generator().manual_seed(3)
    A = torch.randn(4, 32, 3, generator=g, dtype=F64)
    B = torch.randn(4, 32, 3, generator=g, dtype=F64) * 0.8
    ref = linking_number(A, B)
    assert torch.allclose(linking_number(A, B, chunk_pairs=chunk_pairs), ref, atol=1e-12, rtol=0)
    ref_d = min_segment_distance(A, B)
    assert torch.allclose(min_segment_distance(A, B, chunk_pairs=chunk_pairs), ref_d, atol=1e-12, rtol=0)


def test_float32_fast_path_is_close_and_float32():
    a, b = torus_link(64, 2)
    fast = linking_number(a.float(), b.float(), accurate=False)
    assert fast.dtype == torch.float32
    assert fast.item() == pytest.approx(-2.0, abs=1e-4)
    exact = linking_number(a.float(), b.float())
    assert exact.dtype == F64 and exact.item() == pytest.approx(-2.0, abs=1e-9)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="hardware condition: no CUDA device here")
def test_cuda_agrees_with_cpu():
    g = torch.Generator().manual_seed(4)
    pairs = list(example_pairs(64).values())
    A = torch.stack([_smooth_field(p.a, g, 0.02) for p in pairs])
    Bs = torch.stack([p.b for p in pairs])
    cpu = hv_signature(A, Bs)
    gpu = hv_signature(A.cuda(), Bs.cuda())
    assert torch.allclose(gpu.value.cpu(), cpu.value, atol=1e-10)
    assert torch.equal(gpu.hv.cpu(), cpu.hv) and torch.equal(gpu.valid.cpu(), cpu.valid)
    assert torch.allclose(gpu.min_distance.cpu(), cpu.min_distance, atol=1e-10)


# ----------------------------------------------------------------------------------- segment distances


def _brute_segment_distance(a, b, samples=400):
    """Dense sampling of both closed polylines: an upper bound that converges to the exact minimum."""
    t = torch.linspace(0, 1, samples, dtype=F64)[:, None]

    def dense(x):
        x1 = torch.roll(x, -1, 0)
        return (x[:, None] + t * (x1 - x)[:, None]).reshape(-1, 3)

    return torch.cdist(dense(a), dense(b)).min()


def test_min_segment_distance_matches_dense_sampling():
    g = torch.Generator().manual_seed(5)
    for _ in range(4):
        a = torch.randn(5, 3, generator=g, dtype=F64)
        b = torch.randn(4, 3, generator=g, dtype=F64) + 0.5
        exact = min_segment_distance(a, b).item()
        brute = _brute_segment_distance(a, b).item()
        assert exact <= brute + 1e-12
        assert brute - exact < 5e-3


def test_min_segment_distance_special_cases():
    sq = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=F64)
    # parallel square above: distance is the height
    assert min_segment_distance(sq, sq + torch.tensor([0.3, 0.2, 0.25], dtype=F64)).item() == pytest.approx(0.25)
    # duplicated points (zero-length segments at junctions) change nothing
    dup = torch.cat([sq[:2], sq[1:2], sq[2:]], 0)
    other = circle(16, radius=0.2, centre=(0.5, 0.5, 0.7))
    assert min_segment_distance(dup, other).item() == pytest.approx(min_segment_distance(sq, other).item())
    # an edge crossing through another edge: zero
    cross = torch.tensor([[0.5, -0.5, -0.5], [0.5, 0.5, 0.5], [0.5, -2.0, 0.5]], dtype=F64)
    assert min_segment_distance(sq, cross).item() == pytest.approx(0.0, abs=1e-12)


# ------------------------------------------------------------------------------------------ hv_signature


def test_hv_signature_on_examples_is_valid_and_exact():
    pairs = example_pairs(48)
    A = torch.stack([p.a for p in pairs.values()])
    B = torch.stack([p.b for p in pairs.values()])
    res = hv_signature(A, B)
    assert isinstance(res, HvResult)
    assert res.hv.dtype == torch.long and res.valid.dtype == torch.bool
    assert res.hv.tolist() == [p.expected for p in pairs.values()]
    assert res.valid.all()
    assert torch.allclose(res.min_distance, min_segment_distance(A, B))


def test_hv_signature_flags_contact_and_near_contact():
    a = circle(64)  # unit circle, a vertex at (1, 0, 0)
    # ring in the xz plane whose vertex (c - 0.5, 0, 0) touches a's vertex (1, 0, 0); moved by -x it is
    # linked (pierces a's disk once at x = 1 - d, leaves it at x = 2 - d)
    touching = circle(64, radius=0.5, centre=(1.5, 0.0, 0.0), plane="xz")
    # pulled just inside / well inside the contact tolerance: still linked
    near = touching - torch.tensor([0.0005, 0.0, 0.0], dtype=F64)
    clear = touching - torch.tensor([0.01, 0.0, 0.0], dtype=F64)
    res = hv_signature(a, torch.stack([touching, near, clear]), tol=1e-3)
    assert res.valid.tolist() == [False, False, True]
    assert torch.isfinite(res.value).all()
    assert res.min_distance[0].item() == pytest.approx(0.0, abs=1e-12)
    assert res.min_distance[1].item() == pytest.approx(0.0005, rel=2e-2)
    assert res.min_distance[2].item() == pytest.approx(0.01, rel=2e-2)
    assert res.hv[1].item() == res.hv[2].item() == -1 and abs(res.value[1].item() + 1) < 1e-9
    # at contact the raw value is whatever the ill-defined corner terms give: finite, flagged invalid
    assert math.isfinite(res.value[0].item())


def test_hv_signature_nan_env_is_invalid_and_others_unaffected():
    a, b = _hopf(32)
    A = torch.stack([a, a.clone(), a])
    A[1, 3, 0] = float("nan")
    res = hv_signature(A, b)
    assert res.valid.tolist() == [True, False, True]
    assert res.hv.tolist() == [-1, 0, -1]
    assert math.isnan(res.value[1].item()) and math.isnan(res.min_distance[1].item())
    with pytest.raises(ValueError, match="NaN"):
        linking_number(A, b)
    lk = linking_number(A, b, check_finite=False)
    assert math.isnan(lk[1].item()) and lk[0].item() == pytest.approx(-1.0)


@pytest.mark.parametrize(
    "a_shape,b_shape,match",
    [
        ((8, 2), (8, 3), r"\[\.\.\., N, 3\]"),
        ((2, 3), (8, 3), "at least 3 points"),
        ((2, 8, 3), (3, 8, 3), "broadcast"),
        ((3,), (8, 3), r"\[\.\.\., N, 3\]"),
    ],
)
def test_bad_shapes_raise_clear_errors(a_shape, b_shape, match):
    with pytest.raises(ValueError, match=match):
        linking_number(torch.zeros(a_shape), torch.zeros(b_shape))
    with pytest.raises(ValueError, match=match):
        hv_signature(torch.zeros(a_shape), torch.zeros(b_shape))


def test_bad_options_raise():
    a, b = _hopf(16)
    with pytest.raises(ValueError, match="backend"):
        linking_number(a, b, backend="fast")
    with pytest.raises(ValueError, match="chunk_pairs"):
        linking_number(a, b, chunk_pairs=0)
    with pytest.raises(ValueError, match="tol"):
        hv_signature(a, b, tol=float("nan"))
    with pytest.raises(TypeError):
        linking_number("not points", b)


def test_integer_and_float32_inputs_compute_in_float64():
    a, b = _hopf(24)
    out = linking_number(a.float(), (b * 1000).round().long() / 1000)
    assert out.dtype == F64 and out.item() == pytest.approx(-1.0, abs=1e-9)
    sq = torch.tensor([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0]])
    ring = torch.tensor([[2, 2, -1], [2, 2, 1], [2, 6, 1], [2, 6, -1]])
    assert linking_number(sq, ring).dtype == F64
    assert abs(linking_number(sq, ring).item()) == pytest.approx(1.0)


# --------------------------------------------------------------------------------------- compiled path


def test_compiled_backend_matches_eager():
    """hv_signature's fused torch.compile kernel (shared and per-env obstacles); ~30-60 s of compiling on a
    busy 2-core machine the first time, much less once inductor's disk cache is warm."""
    g = torch.Generator().manual_seed(6)
    pairs = list(example_pairs(24).values())
    A = torch.stack([_smooth_field(p.a, g, 0.02) for p in pairs] * 3)  # [15, 24, 3]
    ring = pairs[0].b
    Bs = torch.stack([p.b for p in pairs])
    with warnings.catch_warnings():  # a silent fallback to eager would hide a broken compiled kernel
        warnings.filterwarnings("error", message=".*torch.compile is unavailable")
        # the shared-obstacle case a simulation uses, chunked to exercise the driver
        comp = hv_signature(A, ring, backend="compiled", chunk_pairs=2000)
        per_env = hv_signature(A[:5], Bs[:5], backend="compiled")  # per-env obstacles: own specialisation
    refs = (hv_signature(A, ring, backend="eager"), hv_signature(A[:5], Bs[:5], backend="eager"))
    for got, ref in zip((comp, per_env), refs):
        assert torch.allclose(got.value, ref.value, atol=1e-11, rtol=0)
        assert torch.allclose(got.min_distance, ref.min_distance, atol=1e-11, rtol=0)
        assert torch.equal(got.hv, ref.hv) and torch.equal(got.valid, ref.valid)


def test_compile_failure_falls_back_to_eager_with_one_warning(monkeypatch):
    from topovla_ms import topology

    monkeypatch.setattr(topology, "_COMPILED", {})
    monkeypatch.setattr(topology, "_COMPILED_OK", set())

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch, "compile", broken)
    a, b = _hopf(16)
    with pytest.warns(RuntimeWarning, match="torch.compile is unavailable"):
        assert linking_number(a, b, backend="compiled").item() == pytest.approx(-1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert hv_signature(a, b, backend="compiled").hv.item() == -1  # no second warning


# -------------------------------------------------------------------------------------------- VirtualLoop


def test_virtual_loop_derives_traversal_from_pairings():
    loop = VirtualLoop(
        paths=("left_arm", "box", "right_arm"),
        pairings=(("left_arm:end", "box:start"), ("box:end", "right_arm:end"), ("right_arm:start", "left_arm:start")),
    )
    assert loop.traversal == (("left_arm", False), ("box", False), ("right_arm", True))
    left = torch.tensor([[[0.0, 1, 0], [0, 1, 1]]])
    box = torch.tensor([[[0.0, 0.5, 1], [0, -0.5, 1]]])
    right = torch.tensor([[[0.0, -1, 0], [0, -1, 1]]])
    pts = loop.assemble({"left_arm": left, "box": box, "right_arm": right, "unused": torch.zeros(1, 5, 3)})
    expected = torch.tensor([[[0.0, 1, 0], [0, 1, 1], [0, 0.5, 1], [0, -0.5, 1], [0, -1, 1], [0, -1, 0]]])
    assert torch.equal(pts, expected)
    # the same loop written as an explicit chain
    assert VirtualLoop.chain(["left_arm", "box", ("right_arm", True)]).traversal == loop.traversal
    # the pairing order and the side a pair is written from do not matter
    again = VirtualLoop(
        paths=("box", "left_arm", "right_arm"),
        pairings=(("left_arm:start", "right_arm:start"), ("right_arm:end", "box:end"), ("box:start", "left_arm:end")),
    )
    assert again.traversal == (("box", False), ("right_arm", True), ("left_arm", False))
    assert torch.equal(again.assemble({"left_arm": left, "box": box, "right_arm": right}).roll(2, 1), pts)


def test_virtual_loop_single_path_and_broadcast():
    rope = VirtualLoop(paths=("rope",), pairings=(("rope:end", "rope:start"),))
    x = torch.randn(4, 10, 3)
    assert torch.equal(rope.assemble({"rope": x}), x)
    two = VirtualLoop.chain(["arm", "obj"])
    arm = torch.randn(4, 5, 3)
    obj = torch.randn(6, 3)  # shared across envs
    out = two.assemble({"arm": arm, "obj": obj.double()})
    assert out.shape == (4, 11, 3) and out.dtype == F64
    assert torch.equal(out[2, 5:], obj.double())


@pytest.mark.parametrize(
    "paths,pairings,match",
    [
        (("a", "b"), (("a:end", "b:start"),), "without a pairing"),
        (("a", "b"), (("a:end", "b:start"), ("b:end", "a:end")), "more than one pairing"),
        (("a", "b"), (("a:end", "a:start"), ("b:end", "b:start")), "more than one loop"),
        (("a",), (("a:end", "c:start"),), "unknown path"),
        (("a",), (("a:end", "a:end"),), "more than one pairing|itself"),
        (("a",), (("a.end", "a:start"),), "name:start"),
        (("a", "a"), (("a:end", "a:start"),), "unique"),
        ((), (), "at least one path"),
    ],
)
def test_virtual_loop_rejects_bad_pairings(paths, pairings, match):
    with pytest.raises(ValueError, match=match):
        VirtualLoop(paths=paths, pairings=pairings)


def test_virtual_loop_assemble_errors():
    loop = VirtualLoop.chain(["arm", "obj"])
    with pytest.raises(KeyError, match="obj"):
        loop.assemble({"arm": torch.zeros(2, 3, 3)})
    with pytest.raises(ValueError, match="arm"):
        loop.assemble({"arm": torch.zeros(2, 3, 2), "obj": torch.zeros(2, 3, 3)})
    with pytest.raises(ValueError, match="broadcast"):
        loop.assemble({"arm": torch.zeros(2, 3, 3), "obj": torch.zeros(3, 3, 3)})
    with pytest.raises(ValueError, match="at least 3"):
        loop.assemble({"arm": torch.zeros(2, 1, 3), "obj": torch.zeros(2, 1, 3)})


def test_virtual_edge_changes_hv_when_routed_around_a_post():
    """Box-pickup-like geometry: arm + box closed by virtual edges, a rectangular rack frame as O."""
    # rack frame: a vertical rectangle in the x = 0 plane (two posts and two bars)
    rack = torch.tensor([[0, -0.3, 0.0], [0, 0.3, 0.0], [0, 0.3, 0.6], [0, -0.3, 0.6]], dtype=F64)
    loop = VirtualLoop(paths=("arm", "box"), pairings=(("arm:end", "box:start"), ("box:end", "arm:start")))
    box = torch.tensor([[0.3, 0.0, 0.3], [0.5, 0.0, 0.3]], dtype=F64)  # handle-to-handle, x > 0 side

    def arm(*pts):  # base, then the given link points, the last one being the gripper
        return torch.tensor([[0.6, 0.0, 0.0], *pts], dtype=F64)

    # arm reaching the handle on the same side of the rack: virtual edges stay at x > 0 -> h^v = 0
    same_side = arm([0.6, 0.0, 0.5], [0.35, 0.0, 0.45])
    # arm whose links pass between the posts to the far side (x < 0) with the gripper above the top bar:
    # the virtual edge to the handle passes over the bar, so the loop threads the frame once
    through = arm([-0.4, 0.0, 0.2], [-0.2, 0.0, 1.0])
    # the same arm with the gripper low: its virtual edge pierces the frame a second time -> 0 again
    twice = arm([-0.4, 0.0, 0.2], [-0.2, 0.0, 0.4])
    res = hv_signature(loop.assemble({"arm": torch.stack([same_side, through, twice]), "box": box}), rack)
    assert res.valid.all()
    assert res.hv[0].item() == 0 and abs(res.hv[1].item()) == 1 and res.hv[2].item() == 0


def test_hv_demo_prints_every_example(capsys):
    import argparse

    from topovla_ms import hv_demo

    parser = argparse.ArgumentParser()
    hv_demo.add_arguments(parser)
    assert hv_demo.run(parser.parse_args(["--points", "32"])) == 0
    out = capsys.readouterr().out
    for p in example_pairs(32).values():
        assert p.description in out
    assert "all 5 examples match" in out
    with pytest.raises(ValueError, match=">= 16"):
        hv_demo.run(parser.parse_args(["--points", "8"]))


# ------------------------------------------------------------------------------------- small-input path


def test_small_input_path_matches_eager_kernels():
    """``auto`` sends one-env-sized calls to the single-pass kernel (numpy on the CPU, torch elsewhere):
    same signatures, validity and (to rounding) values as the GEMM kernels, incl. NaN and broadcasting."""
    from topovla_ms import topology

    g = torch.Generator().manual_seed(11)
    for trial in range(60):
        n, m = int(torch.randint(3, 41, (1,), generator=g)), int(torch.randint(3, 17, (1,), generator=g))
        batch = 1 + trial % 3
        a = torch.randn(batch, n, 3, generator=g, dtype=F64)
        b = torch.randn(1 if trial % 2 else batch, m, 3, generator=g, dtype=F64) * 0.8
        if trial % 5 == 0:
            a[-1, 1, 2] = float("nan")
        assert topology._use_small(*topology._prepare(a, b, True, False)[:2], None, None)
        got, ref = hv_signature(a, b), hv_signature(a, b, backend="eager")
        assert torch.equal(got.hv, ref.hv) and torch.equal(got.valid, ref.valid)
        assert got.hv.dtype == torch.long and got.value.dtype == F64 and got.valid.dtype == torch.bool
        fin = torch.isfinite(ref.value)
        assert torch.equal(torch.isfinite(got.value), fin) and torch.equal(torch.isfinite(got.min_distance), fin)
        assert torch.allclose(got.value[fin], ref.value[fin], atol=1e-11, rtol=0)
        assert torch.allclose(got.min_distance[fin], ref.min_distance[fin], atol=1e-9, rtol=0)
        # the torch twin of the kernel (used on CUDA) agrees with the numpy one
        pa, pb, _ = topology._prepare(a, b, True, False)
        lk_t, d2_t = topology._small_pairs(pa, pb, True, True)
        lk_n, d2_n = topology._small(pa, pb, True, True)
        assert torch.allclose(lk_t, lk_n, atol=1e-12, rtol=0, equal_nan=True)
        assert torch.allclose(d2_t, d2_n, atol=1e-12, rtol=0, equal_nan=True)
    a, b = _hopf(12)
    assert linking_number(a.float(), b.float(), accurate=False).dtype == torch.float32
    assert min_segment_distance(a, b).item() == pytest.approx(
        min_segment_distance(a, b, backend="eager").item(), abs=1e-12
    )
    inf = a.clone()
    inf[0, 0] = float("inf")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy RuntimeWarning from inf - inf
        res = hv_signature(inf, b)
    assert not res.valid.item() and res.hv.item() == 0


def test_small_input_path_dtypes_and_grid_broadcast():
    a, b = _hopf(10)
    for dt in (torch.float32, torch.bfloat16, torch.float16):
        res = hv_signature(a.to(dt), b.to(dt))
        assert res.hv.item() == -1 and res.valid.item() and res.value.dtype == F64
    A = torch.stack([a, a + 0.05, -a])  # [3, 10, 3]
    Bs = torch.stack([b, b * 1.1])  # [2, 10, 3]
    got, ref = hv_signature(A[:, None], Bs[None]), hv_signature(A[:, None], Bs[None], backend="eager")
    assert got.hv.shape == (3, 2) and torch.equal(got.hv, ref.hv) and torch.equal(got.valid, ref.valid)
    assert torch.allclose(got.value, ref.value, atol=1e-11, rtol=0)
    one = hv_signature(a, b)  # unbatched: 0-d results
    assert one.hv.shape == () and one.value.shape == () and one.valid.shape == ()


def test_compiled_small_loop_matches_numpy_kernel(monkeypatch):
    """The Numba loop (default CPU per-step path) and the numpy whole-array kernel compute the same
    linking sums and distances, broadcast either way, NaN included; TOPOVLA_TOPOLOGY_JIT=0 selects numpy."""
    from topovla_ms import linking_jit, topology

    assert linking_jit.available(), "numba is a dependency: the compiled kernel must build here"
    rng = np.random.default_rng(3)
    for trial in range(80):
        n, m = int(rng.integers(3, 40)), int(rng.integers(3, 40))
        ba, bb = [(1, 1), (3, 1), (1, 3), (2, 2)][trial % 4]
        a, b = rng.normal(size=(ba, n, 3)), rng.normal(size=(bb, m, 3)) * rng.uniform(0.2, 2.0)
        if trial % 7 == 0:
            a[-1, 2, 0] = np.nan
        lk_j, d2_j = linking_jit.small_pairs(a, b)
        with np.errstate(all="ignore"):
            lk_n, d2_n = topology._small_pairs(a, b, True, True, ops=topology._NumpyOps)
        np.testing.assert_allclose(lk_j, lk_n, atol=1e-10, rtol=0)
        np.testing.assert_allclose(d2_j, d2_n, atol=1e-13, rtol=1e-10)
    a, b = _hopf(12)
    fast = hv_signature(a, b)
    monkeypatch.setenv("TOPOVLA_TOPOLOGY_JIT", "0")
    assert not topology._jit_ready()
    slow = hv_signature(a, b)
    assert fast.hv.item() == slow.hv.item() == -1
    assert fast.value.item() == pytest.approx(slow.value.item(), abs=1e-12)
