"""segment.reference: the appearance model on synthetic frames, the stage's frame pairing and its
configuration errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from mlrecon.render.mesh import make_linear_probe
from mlrecon.runtime.messages import CameraInfo, Image, Pose
from mlrecon.runtime.stage import StageConfigError, StageContext
from mlrecon.stages.segment import ReferenceSegmenter, render_references
from mlrecon.track.appearance import ReferenceAppearance, SegmentParams, color_features, fit_plane_ransac
from mlrecon.track.testscene import Frame, TestScene


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)


def test_color_features_ignore_brightness_within_a_bin() -> None:
    a = color_features(np.array([[100, 50, 50]], np.uint8))
    b = color_features(np.array([[104, 52, 52]], np.uint8))
    c = color_features(np.array([[50, 100, 50]], np.uint8))
    assert a[0] == b[0] and a[0] != c[0]


def test_plane_fit() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.2, 0.2, (500, 2))
    P = np.column_stack([xy, 0.6 + 0.1 * xy[:, 0]])
    P[:50, 2] -= 0.05  # outliers nearer the camera
    n, d = fit_plane_ransac(P, rng)  # type: ignore[misc]
    assert abs(n @ np.array([-0.1, 0, 1]) / np.linalg.norm([-0.1, 0, 1])) == pytest.approx(1, abs=1e-6)
    assert d < 0  # normal towards the camera


def test_segments_the_probe_beside_the_hand() -> None:
    rng = np.random.default_rng(0)
    sc = TestScene()
    model = ReferenceAppearance(render_references(sc.probe), SegmentParams(object_size_m=0.17))
    ious = []
    for x in (-0.06, 0.0, 0.05):
        f = sc.render(sc.probe_pose_W(x, 0.01, np.array([0.1, 0.2, 0.0])), rng)
        m = model.segment(f.color, f.depth, sc.K)
        ious.append(_iou(m, f.mask))
    assert min(ious) > 0.6, ious
    # with no probe in view the mask is (nearly) empty
    empty = TestScene(hand=False)
    g = empty.render(empty.probe_pose_W(0.0, 0.0) @ np.diag([1, 1, 1, 1.0]), rng)
    g_color = g.color.copy()
    g_color[g.mask] = (200, 190, 170)
    g_depth = g.depth.copy()
    g_depth[g.mask] = 0
    assert model.segment(g_color, g_depth, sc.K).sum() < 0.2 * f.mask.sum()


def _stage(tmp_path: Path, **params: object) -> ReferenceSegmenter:
    p = {k: v.default for k, v in ReferenceSegmenter.params.items()}
    p.update(params)
    st = ReferenceSegmenter(
        p, StageContext("segment", np.random.default_rng(0), base_dir=tmp_path, cache_dir=tmp_path)
    )
    st.setup()
    return st


def test_stage_pairs_color_and_depth_in_either_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0), rng)
    st = _stage(tmp_path)
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    assert list(st.process("color", 10, Image(f.color, "rgb8"))) == []
    out = list(st.process("depth", 10, Image(f.depth, "32FC1")))
    assert len(out) == 1 and out[0].port == "mask" and out[0].log_time_ns == 10
    m = out[0].payload
    assert m.encoding == "mono8" and m.data.shape == f.mask.shape and set(np.unique(m.data)) <= {0, 255}
    assert _iou(m.data > 0, f.mask) > 0.6
    assert list(st.process("depth", 20, Image(f.depth, "32FC1"))) == []
    assert len(list(st.process("color", 20, Image(f.color, "rgb8")))) == 1


def test_reference_files(tmp_path: Path) -> None:
    refs = render_references(make_linear_probe())
    for i, (img, m) in enumerate(refs):
        np.save(tmp_path / f"ref{i}.npy", img)
        np.save(tmp_path / f"mask{i}.npy", m)
    st = _stage(
        tmp_path, reference_images=["ref0.npy", "ref1.npy"], reference_masks=["mask0.npy", "mask1.npy"]
    )
    assert st.model.h_fg.sum() == pytest.approx(1.0)
    with pytest.raises(StageConfigError, match="reference_masks"):
        _stage(tmp_path, reference_images=["ref0.npy"], reference_masks=[])
    with pytest.raises(StageConfigError, match="nope.npy"):
        _stage(tmp_path, reference_images=["nope.npy"], reference_masks=["mask0.npy"])
    np.save(tmp_path / "empty.npy", np.zeros_like(refs[0][1]))
    with pytest.raises(StageConfigError, match="empty"):
        _stage(tmp_path, reference_images=["ref0.npy"], reference_masks=["empty.npy"])


def test_probe_pixels_without_depth_join_the_mask_they_touch() -> None:
    """A depth hole over part of the probe (projector shadow, grazing sides) stays in the mask; a
    probe-coloured patch without depth that touches nothing of the probe does not."""
    rng = np.random.default_rng(1)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.01, np.array([0.1, 0.2, 0.0])), rng)
    vs, us = np.nonzero(f.mask)
    color, depth = f.color.copy(), f.depth.copy()
    # a hole 6 pixels wide along the probe's right edge in each row, as a projector shadow leaves it
    right = np.zeros_like(f.mask)
    for v in np.unique(vs):
        u1 = us[vs == v].max()
        right[v, max(u1 - 5, 0) : u1 + 1] = True
    hole = right & f.mask
    depth[hole] = 0
    # a patch of the probe's own colour, far from it, on a depth hole of the table
    patch = (slice(20, 45), slice(20, 45))
    color[patch] = np.median(f.color[f.mask & ~hole], axis=0).astype(np.uint8)
    depth[patch] = 0
    model = ReferenceAppearance(render_references(sc.probe), SegmentParams(object_size_m=0.17))
    m = model.segment(color, depth, sc.K)
    assert (m & hole).sum() > 0.8 * hole.sum(), ((m & hole).sum(), hole.sum())
    assert not m[patch].any()
    assert (m & ~f.mask).sum() < 0.05 * f.mask.sum()
    # without the growth the hole is lost: the test measures the growth, not the scene
    bare = ReferenceAppearance(render_references(sc.probe), SegmentParams(object_size_m=0.17, grow_px=0))
    assert (bare.segment(color, depth, sc.K) & hole).sum() < 0.3 * hole.sum()


def test_a_speckled_dark_surface_does_not_outgrow_the_probe() -> None:
    """A probe-coloured surface above the table seen in speckles (a phantom's dark side face at a grazing
    angle: small blocks with depth, the gaps without) is many small pieces; grown, it would be one blob
    larger than the probe. The probe is chosen before the growth, so it stays the mask."""
    rng = np.random.default_rng(2)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.01, np.array([0.1, 0.2, 0.0])), rng)
    color, depth = f.color.copy(), f.depth.copy()
    probe_rgb = np.median(f.color[f.mask], axis=0).astype(np.uint8)
    H, W = f.mask.shape
    vs, us = np.nonzero(f.mask)
    # a strip 1.5 times the probe's area, in the rows farthest from the probe
    rows = slice(H - 34, H - 4) if vs.mean() < H / 2 else slice(4, 34)
    strip = np.zeros_like(f.mask)
    strip[rows, 4 : 4 + int(1.5 * f.mask.sum() / 30)] = True
    assert not (strip & f.mask).any()
    color[strip] = probe_rgb
    block = np.zeros_like(f.mask)
    vv, uu = np.mgrid[0:H, 0:W]
    block = strip & (vv % 6 < 4) & (uu % 6 < 4)  # 4x4 blocks with depth 2 px apart
    depth[strip] = 0
    depth[block] = f.depth[block] - 0.03  # 3 cm above the table
    # pieces count as the same probe within the object's projected size: the strip is farther than that
    size = 0.05
    r_px = sc.K[0, 0] * size / float(np.median(f.depth[f.mask]))
    sv, su = np.nonzero(strip)
    assert abs(sv.mean() - vs.mean()) > r_px
    model = ReferenceAppearance(render_references(sc.probe), SegmentParams(object_size_m=size))
    m = model.segment(color, depth, sc.K)
    assert not (m & strip).any(), (m & strip).sum()
    # the probe is the mask (the small object size leaves out some of its own farther pieces)
    assert (m & f.mask).sum() > 0.5 * f.mask.sum()


def test_the_stage_passes_grow_px_to_the_model(tmp_path: Path) -> None:
    assert _stage(tmp_path).model.p.grow_px == SegmentParams().grow_px > 0
    assert _stage(tmp_path, grow_px=0).model.p.grow_px == 0


def test_the_tracked_pose_picks_the_probe_over_a_larger_probe_coloured_surface(tmp_path: Path) -> None:
    """A probe-coloured surface above the table larger than the probe (phantom B's dark front face beside
    a hand-covered probe) is the largest piece; with a recent tracked pose the piece in the pose's
    projected box is the probe instead (as segment.sam2's prompt box), and a stale or missing pose leaves
    the largest piece."""
    rng = np.random.default_rng(3)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.01, np.array([0.1, 0.2, 0.0])), rng)
    color, depth = f.color.copy(), f.depth.copy()
    H, W = f.mask.shape
    vs, us = np.nonzero(f.mask)
    rows = slice(H - 44, H - 4) if vs.mean() < H / 2 else slice(4, 44)
    face = np.zeros_like(f.mask)
    face[rows, 4 : 4 + int(2 * f.mask.sum() / 40)] = True
    assert not (face & f.mask).any()
    color[face] = np.median(f.color[f.mask], axis=0).astype(np.uint8)
    depth[face] = f.depth[face] - 0.03  # 3 cm above the table

    def mask_at(t: int, pose: Pose | None, t_pose: int = 0) -> np.ndarray:
        st = _stage(tmp_path)
        st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
        if pose is not None:
            st.process("pose", t_pose, pose)
        list(st.process("color", t, Image(color, "rgb8")))
        (out,) = st.process("depth", t, Image(depth, "32FC1"))
        return np.asarray(out.payload.data > 0)

    second = 10**9 // 3
    largest = mask_at(second, None)
    assert (largest & face).sum() > 0.5 * face.sum() and (largest & f.mask).sum() < 0.2 * f.mask.sum()
    anchored = mask_at(second, Pose(f.T_C_P), t_pose=0)
    assert _iou(anchored, f.mask) > 0.6 and not (anchored & face).any()
    assert (mask_at(3 * second, Pose(f.T_C_P), t_pose=0) & face).sum() > 0.5 * face.sum()  # 1 s old
    assert (mask_at(second, Pose.missing(), t_pose=0) & face).sum() > 0.5 * face.sum()


def _paint(f: Frame, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``f``'s colour and depth with ``region`` painted in the probe's median colour, 3 cm above the
    surface there (a dark surface of the phantom that passes the colour and height tests)."""
    color, depth = f.color.copy(), f.depth.copy()
    color[region] = np.median(f.color[f.mask], axis=0).astype(np.uint8)
    depth[region] = f.depth[region] - 0.03
    return color, depth


def test_pieces_that_cannot_be_one_probe_are_left_out() -> None:
    """A probe-coloured strip beside the probe, within the probe's size of it in the image but wide across
    it (phantom B's front face below a hand-covered probe), does not fit one probe together with the probe:
    it is left out; without the probe's dimensions it is kept."""
    rng = np.random.default_rng(4)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.01, np.array([0.1, 0.2, 0.0])), rng)
    vs, us = np.nonzero(f.mask)
    strip = np.zeros_like(f.mask)
    top = vs.max() + 12 if vs.mean() < sc.height / 2 else vs.min() - 18
    u0 = max(int(us.mean()) - 90, 0)
    strip[top : top + 6, u0 : u0 + 180] = True  # 16 cm wide at 0.5 m
    assert not (strip & f.mask).any()
    color, depth = _paint(f, strip)
    dims = tuple(float(x) for x in sc.probe.vertices.max(0) - sc.probe.vertices.min(0))
    size = float(np.linalg.norm(dims))
    kept = ReferenceAppearance(render_references(sc.probe), SegmentParams(object_size_m=size))
    assert (kept.segment(color, depth, sc.K) & strip).sum() > 0.5 * strip.sum()
    fit = ReferenceAppearance(
        render_references(sc.probe),
        SegmentParams(object_size_m=size, object_dims_m=dims),  # type: ignore[arg-type]
    )
    m = fit.segment(color, depth, sc.K)
    assert not (m & strip).any() and _iou(m, f.mask) > 0.6


def test_the_mask_follows_the_probe_rather_than_a_larger_surface() -> None:
    """A probe-coloured surface a little larger than the probe's largest piece, far from it, appearing after
    the first frame: the piece nearest the last mask stays the probe (``follow_px``); with ``follow_px`` 0
    the largest wins, and so does a surface over twice the followed piece (``follow_min_fraction``: the
    last mask, unconfirmed by a pose, may have been the wrong surface)."""
    rng = np.random.default_rng(5)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.01, np.array([0.1, 0.2, 0.0])), rng)
    H, W = f.mask.shape
    vs, us = np.nonzero(f.mask)
    lab, _ = ndimage.label(f.mask)
    piece = int(np.bincount(lab.ravel())[1:].max())  # the probe's largest piece (the hand splits it)
    rows = slice(H - 64, H - 4) if vs.mean() < H / 2 else slice(4, 64)
    for follow, area, on_probe in ((8, 1.2, True), (0, 1.2, False), (8, 2.5, False)):
        face = np.zeros_like(f.mask)
        face[rows, 4 : 4 + int(area * piece / 60)] = True
        assert not (face & f.mask).any()
        color, depth = _paint(f, face)
        model = ReferenceAppearance(
            render_references(sc.probe), SegmentParams(object_size_m=0.05, follow_px=follow)
        )
        assert _iou(model.segment(f.color, f.depth, sc.K), f.mask) > 0.6
        m = model.segment(color, depth, sc.K)
        assert (_iou(m, f.mask) > 0.6) == on_probe, (follow, area)
        assert (not (m & face).any()) == on_probe, (follow, area)
