"""segment.sam2 and track.foundationpose end to end through onnxruntime, with tiny ONNX models built here
with exactly the tensor names and shapes of samexporter's SAM 2 and of FoundationPose's two exports, and
their pre- and post-processing against hand-computed cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from mlrecon.geometry.transforms import make_T, rotation_angle, so3_exp
from mlrecon.runtime.messages import CameraInfo, Image, Pose
from mlrecon.runtime.stage import StageConfigError, StageContext
from mlrecon.stages.segment import Sam2Segmenter
from mlrecon.stages.track import FoundationPoseTrackStage
from mlrecon.track import foundationpose as fpm
from mlrecon.track import sam2 as sam
from mlrecon.track.projection import projected_box
from mlrecon.track.testscene import TestScene

F32 = TensorProto.FLOAT


def _save(graph: onnx.GraphProto, path: Path) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _const(name: str, a: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(a), name)


# --------------------------------------------------------------------------------------------------------
# SAM 2
# --------------------------------------------------------------------------------------------------------

MASK_OFFSETS = (-40.0, 0.0, 40.0)  # mask k is the prompt box grown by this many 1024-pixels
IOU = (0.5, 0.9, 0.2)  # the decoder prefers mask 1, the exact box


def sam2_encoder(path: Path) -> Path:
    nodes, inits = [], []
    outs = []
    for name, ch, k in (("high_res_feats_0", 32, 4), ("high_res_feats_1", 64, 8), ("image_embed", 256, 16)):
        nodes.append(
            helper.make_node("AveragePool", ["image"], [f"p{k}"], kernel_shape=[k, k], strides=[k, k])
        )
        inits.append(_const(f"w{k}", np.full((ch, 3, 1, 1), 0.1, np.float32)))
        nodes.append(helper.make_node("Conv", [f"p{k}", f"w{k}"], [name]))
        s = 1024 // k
        outs.append(helper.make_tensor_value_info(name, F32, [1, ch, s, s]))
    g = helper.make_graph(
        nodes, "sam2_encoder", [helper.make_tensor_value_info("image", F32, [1, 3, 1024, 1024])], outs, inits
    )
    return _save(g, path)


def sam2_decoder(path: Path) -> Path:
    """masks[l, k] = min(x - x0, x1 - x, y - y0, y1 - y) + offset_k over the 256 x 256 cell centres."""
    L = "L"
    inputs = [
        helper.make_tensor_value_info("image_embed", F32, [1, 256, 64, 64]),
        helper.make_tensor_value_info("high_res_feats_0", F32, [1, 32, 256, 256]),
        helper.make_tensor_value_info("high_res_feats_1", F32, [1, 64, 128, 128]),
        helper.make_tensor_value_info("point_coords", F32, [L, "P", 2]),
        helper.make_tensor_value_info("point_labels", F32, [L, "P"]),
        helper.make_tensor_value_info("mask_input", F32, [L, 1, 256, 256]),
        helper.make_tensor_value_info("has_mask_input", F32, [L]),
    ]
    c = (np.arange(256, dtype=np.float32) + 0.5) * 4.0
    inits = [
        _const("gx", c.reshape(1, 1, 256)),
        _const("gy", c.reshape(1, 256, 1)),
        _const("i0", np.array(0, np.int64)),
        _const("i1", np.array(1, np.int64)),
        _const("shape_l11", np.array([-1, 1, 1], np.int64)),
        _const("ax1", np.array([1], np.int64)),
        _const("iou", np.array([IOU], np.float32)),
        _const("zero", np.array(0.0, np.float32)),
    ]
    nodes = [
        helper.make_node("Gather", ["point_coords", "i0"], ["c0"], axis=1),  # [L, 2]
        helper.make_node("Gather", ["point_coords", "i1"], ["c1"], axis=1),
    ]
    for src, name, idx in (("c0", "x0", "i0"), ("c0", "y0", "i1"), ("c1", "x1", "i0"), ("c1", "y1", "i1")):
        nodes.append(helper.make_node("Gather", [src, idx], [name + "_"], axis=1))
        nodes.append(helper.make_node("Reshape", [name + "_", "shape_l11"], [name]))
    nodes += [
        helper.make_node("Sub", ["gx", "x0"], ["a"]),
        helper.make_node("Sub", ["x1", "gx"], ["b"]),
        helper.make_node("Sub", ["gy", "y0"], ["c"]),
        helper.make_node("Sub", ["y1", "gy"], ["d"]),
        helper.make_node("Min", ["a", "b", "c", "d"], ["base"]),  # [L, 256, 256]
    ]
    parts = []
    for k, off in enumerate(MASK_OFFSETS):
        inits.append(_const(f"off{k}", np.array(off, np.float32)))
        nodes.append(helper.make_node("Add", ["base", f"off{k}"], [f"m{k}"]))
        nodes.append(helper.make_node("Unsqueeze", [f"m{k}", "ax1"], [f"u{k}"]))
        parts.append(f"u{k}")
    nodes.append(helper.make_node("Concat", parts, ["masks"], axis=1))
    nodes += [
        helper.make_node("ReduceSum", ["point_labels", "ax1"], ["ls"], keepdims=1),  # [L, 1]
        helper.make_node("Mul", ["ls", "zero"], ["lz"]),
        helper.make_node("Add", ["lz", "iou"], ["iou_predictions"]),
    ]
    outs = [
        helper.make_tensor_value_info("masks", F32, [L, 3, 256, 256]),
        helper.make_tensor_value_info("iou_predictions", F32, [L, 3]),
    ]
    return _save(helper.make_graph(nodes, "sam2_decoder", inputs, outs, inits), path)


@pytest.fixture(scope="module")
def sam_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("sam2")
    return sam2_encoder(d / "encoder.onnx"), sam2_decoder(d / "decoder.onnx")


def test_sam2_preprocess_by_hand() -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    img[:] = (182, 173, 161)  # ~ mean + std per channel
    pre = sam.preprocess(img)
    assert pre.tensor.shape == (1, 3, 1024, 1024) and pre.tensor.dtype == np.float32
    assert pre.scale == pytest.approx(1.6)
    expect = (np.array([182, 173, 161]) - sam.MEAN) / sam.STD
    assert pre.tensor[0, :, 100, 100] == pytest.approx(expect, rel=1e-5)
    assert np.all(pre.tensor[0, :, 768:, :] == 0)  # padding below the 768 resized rows
    coords, labels = sam.box_prompt(np.array([100, 50, 300, 200]), pre.scale)
    assert coords.shape == (1, 2, 2) and coords[0].tolist() == [[160, 80], [480, 320]]
    assert labels.tolist() == [[2.0, 3.0]]


def test_sam2_end_to_end_box_gives_box_mask(sam_files: tuple[Path, Path]) -> None:
    model = sam.Sam2(*sam_files)
    img = np.full((480, 640, 3), 90, np.uint8)
    mask, score = model.segment(img, np.array([100.0, 50.0, 300.0, 200.0]))
    assert score == pytest.approx(0.9)  # mask 1 chosen
    assert mask.shape == (480, 640)
    box = np.zeros_like(mask)
    box[50:201, 100:301] = True
    iou = (mask & box).sum() / (mask | box).sum()
    assert iou > 0.97
    assert mask[125, 200] and not mask[20, 200] and not mask[125, 320]


def test_sam2_stage_prompts_with_projected_pose(sam_files: tuple[Path, Path], tmp_path: Path) -> None:
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0), np.random.default_rng(0))
    params = {k: p.default for k, p in Sam2Segmenter.params.items()}
    params.update(encoder=str(sam_files[0]), decoder=str(sam_files[1]), box_margin_px=0.0)
    st = Sam2Segmenter(params, StageContext("sam2", np.random.default_rng(0), cache_dir=tmp_path))
    st.setup()
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    # no pose yet: the reference appearance model's mask gives the box
    st.process("depth", 1, Image(f.depth, "32FC1"))
    out = list(st.process("color", 1, Image(f.color, "rgb8")))
    assert len(out) == 1
    m1 = out[0].payload.data > 0
    ys, xs = np.nonzero(f.mask)
    truth_box = np.zeros_like(f.mask)
    truth_box[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1] = True
    assert (m1 & truth_box).sum() / (m1 | truth_box).sum() > 0.6
    # with a pose: the projected model box
    st.process("pose", 1, Pose(f.T_C_P))
    st.process("depth", 2, Image(f.depth, "32FC1"))
    m2 = list(st.process("color", 2, Image(f.color, "rgb8")))[0].payload.data > 0
    b = projected_box(sc.probe.vertices, f.T_C_P, sc.K, sc.width, sc.height)
    assert b is not None
    pb = np.zeros_like(m2)
    pb[int(np.ceil(b[1])) : int(b[3]) + 1, int(np.ceil(b[0])) : int(b[2]) + 1] = True
    assert (m2 & pb).sum() / (m2 | pb).sum() > 0.95
    assert m2[f.mask].mean() > 0.95  # the probe lies inside its projected box


def test_sam2_missing_weights_is_one_sentence(sam_files: tuple[Path, Path], tmp_path: Path) -> None:
    params = {k: p.default for k, p in Sam2Segmenter.params.items()}
    params.update(encoder=str(tmp_path / "nope.onnx"), decoder=str(sam_files[1]))
    st = Sam2Segmenter(params, StageContext("sam2", np.random.default_rng(0)))
    with pytest.raises(StageConfigError, match=r"encoder: .*nope\.onnx does not exist"):
        st.setup()
    params.update(encoder=str(sam_files[1]))  # a decoder where the encoder should be
    with pytest.raises(StageConfigError, match="samexporter"):
        Sam2Segmenter(params, StageContext("sam2", np.random.default_rng(0))).setup()


# --------------------------------------------------------------------------------------------------------
# FoundationPose
# --------------------------------------------------------------------------------------------------------


def fp_refiner(path: Path, scheme: str, trans: np.ndarray, rot: np.ndarray) -> Path:
    """Outputs the constant egocentric delta (trans, rot) for every hypothesis (shape [N, 3] each)."""
    a, b = fpm.SCHEMES[scheme]["inputs"]
    to, ro = fpm.SCHEMES[scheme]["refine_out"]
    inputs = [helper.make_tensor_value_info(n, F32, ["N", 160, 160, 6]) for n in (a, b)]
    inits = [
        _const("axes", np.array([1, 2], np.int64)),
        _const("W", np.zeros((6, 3), np.float32)),
        _const("bt", np.asarray(trans, np.float32)),
        _const("br", np.asarray(rot, np.float32)),
    ]
    nodes = [
        helper.make_node("Add", [a, b], ["ab"]),
        helper.make_node("ReduceMean", ["ab", "axes"], ["m"], keepdims=0),  # [N, 6]
        helper.make_node("MatMul", ["m", "W"], ["z"]),  # [N, 3] zeros
        helper.make_node("Add", ["z", "bt"], [to]),
        helper.make_node("Add", ["z", "br"], [ro]),
    ]
    outs = [helper.make_tensor_value_info(n, F32, ["N", 3]) for n in (to, ro)]
    return _save(helper.make_graph(nodes, "refiner", inputs, outs, inits), path)


def fp_scorer(path: Path, scheme: str) -> Path:
    """score = -mean |rendered - observed| (a real render-and-compare score), [N, 1] or [N]."""
    a, b = fpm.SCHEMES[scheme]["inputs"]
    so = str(fpm.SCHEMES[scheme]["score_out"])
    keep = 1 if scheme == "hwc" else 0
    inputs = [helper.make_tensor_value_info(n, F32, ["N", 160, 160, 6]) for n in (a, b)]
    inits = [_const("axes", np.array([1, 2, 3], np.int64))]
    nodes = [
        helper.make_node("Sub", [a, b], ["d"]),
        helper.make_node("Abs", ["d"], ["ad"]),
        helper.make_node("ReduceMean", ["ad", "axes"], ["md"], keepdims=keep),
        helper.make_node("Neg", ["md"], [so + "_"] if keep else [so]),
    ]
    if keep:
        inits.append(_const("shape", np.array([-1, 1], np.int64)))
        nodes.append(helper.make_node("Reshape", [so + "_", "shape"], [so]))
    outs = [helper.make_tensor_value_info(so, F32, ["N", 1] if keep else ["N"])]
    return _save(helper.make_graph(nodes, "scorer", inputs, outs, inits), path)


def test_crop_window_by_hand() -> None:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    T = make_T(np.eye(3), np.array([0.0, 0.0, 0.5]))
    S = fpm.crop_transform(T, K, diameter=0.1, crop_ratio=1.2)
    # r = 0.06 m -> 60 px at 0.5 m; window [260, 380] x [180, 300] -> 160 px: s = 4/3
    assert S == pytest.approx(np.array([[4 / 3, 0, -4 / 3 * 260], [0, 4 / 3, -4 / 3 * 180], [0, 0, 1]]))
    img = np.tile(np.arange(640, dtype=np.float32), (480, 1))  # value = u
    crop = fpm.warp_crop(img, S)
    assert crop[0, 0] == pytest.approx(260.0) and crop[10, 12] == pytest.approx(260 + 12 * 0.75)


def test_normalized_xyz_by_hand() -> None:
    c = np.array([0.0, 0.0, 0.5])
    xyz = np.array([[[0.025, 0.0, 0.5], [0.0, 0.0, 0.0005], [0.2, 0.0, 0.5]]])  # d/2 = 0.05
    out = fpm.normalize_xyz(xyz, c, diameter=0.1)
    assert out[0, 0] == pytest.approx([0.5, 0.0, 0.0])
    assert np.all(out[0, 1] == 0) and np.all(out[0, 2] == 0)  # no depth; |x| = 4 >= 2
    rgb = np.full((1, 3, 3), 255, np.uint8)
    assert fpm.make_input(rgb, xyz, c, 0.1)[0, 0].tolist() == pytest.approx([1, 1, 1, 0.5, 0, 0])


def test_known_egocentric_delta_gives_known_pose() -> None:
    R_A = so3_exp(np.array([0.3, -0.2, 0.1]))
    T_A = make_T(R_A, np.array([0.01, 0.02, 0.5]))
    rot = np.arctanh(np.array([0.5, 0.0, 0.0]))  # tanh -> 0.5 -> 0.5 * 20 deg = 10 deg about x
    T_B = fpm.apply_delta(T_A[None], np.array([[0.1, -0.2, 0.0]]), rot[None], diameter=0.2)[0]
    assert T_B[:3, 3] == pytest.approx([0.01 + 0.01, 0.02 - 0.02, 0.5])  # trans * d/2
    dR = so3_exp(np.array([np.radians(10.0), 0, 0])).T
    assert T_B[:3, :3] == pytest.approx(dR @ R_A)
    assert np.degrees(rotation_angle(T_B[:3, :3] @ R_A.T)) == pytest.approx(10.0)


@pytest.mark.parametrize("scheme", ["ngc", "hwc"])
def test_foundationpose_end_to_end(scheme: str, tmp_path: Path) -> None:
    names = {"ngc": ("refine_model.onnx", "score_model.onnx"), "hwc": ("refiner_hwc.onnx", "scorer_hwc.onnx")}
    trans = np.array([0.02, 0.0, -0.01], np.float32)
    rot = np.arctanh(np.array([0.0, 0.1, 0.0], np.float32))
    ref = fp_refiner(tmp_path / names[scheme][0], scheme, trans, rot)
    scr = fp_scorer(tmp_path / names[scheme][1], scheme)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0), np.random.default_rng(3))
    fp = fpm.FoundationPose(sc.probe, ref, scr, fpm.FPConfig(views_subdiv=0, n_inplane=2, register_passes=1))
    assert fp.ref_scheme == scheme and fp.score_scheme == scheme
    # the render-and-compare scorer prefers the true pose to one 90 degrees off
    T_true_O = f.T_C_P @ fp.T_P_O
    off = T_true_O.copy()
    off[:3, :3] = so3_exp(np.array([0, 0, np.pi / 2])) @ off[:3, :3]
    s = fp.score(np.stack([T_true_O, off]), f.color, f.depth, sc.K)
    assert s.shape == (2,) and s[0] > s[1]
    # tracking = 2 refine passes of the constant delta, applied to the centred pose
    T1 = fp.track(f.T_C_P, f.color, f.depth, sc.K)
    expect = (
        fpm.apply_delta(
            fpm.apply_delta(T_true_O[None], trans[None], rot[None], fp.diameter),
            trans[None],
            rot[None],
            fp.diameter,
        )[0]
        @ fp.T_O_P
    )
    assert T1 == pytest.approx(expect, abs=1e-6)
    reg = fp.register(f.mask, f.color, f.depth, sc.K)
    assert reg is not None and np.all(np.isfinite(reg))
    assert fp.register(np.zeros_like(f.mask), f.color, f.depth, sc.K) is None


def test_foundationpose_stage(tmp_path: Path) -> None:
    zero = np.zeros(3, np.float32)
    ref = fp_refiner(tmp_path / "refiner_hwc.onnx", "hwc", zero, zero)
    scr = fp_scorer(tmp_path / "scorer_hwc.onnx", "hwc")
    params = {k: p.default for k, p in FoundationPoseTrackStage.params.items()}
    params.update(refiner=str(ref), scorer=str(scr), views_subdiv=0, n_inplane=1, register_passes=1)
    st = FoundationPoseTrackStage(params, StageContext("fp", np.random.default_rng(0), cache_dir=tmp_path))
    st.setup()
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0), np.random.default_rng(4))
    st.process("calibration", 0, CameraInfo(sc.K, sc.width, sc.height))
    st.process("color", 1, Image(f.color, "rgb8"))
    out = list(st.process("depth", 1, Image(f.depth, "32FC1")))
    assert [o.port for o in out] == ["raw"] and not out[0].payload.valid  # no mask yet: no pose
    st.process("color", 2, Image(f.color, "rgb8"))
    st.process("depth", 2, Image(f.depth, "32FC1"))
    # frame 3's mask arrives after its colour and depth: the registration runs then
    st.process("color", 3, Image(f.color, "rgb8"))
    assert list(st.process("depth", 3, Image(f.depth, "32FC1")))[0].payload.valid is False
    st.process("mask", 4, Image(f.mask.astype(np.uint8) * 255, "mono8"))
    st.process("color", 4, Image(f.color, "rgb8"))
    out = list(st.process("depth", 4, Image(f.depth, "32FC1")))
    assert out[0].port == "raw" and out[0].payload.valid
    # a fed-back pose is taken over; zero deltas keep it
    released = list(st.process("reinit", 4, Pose(f.T_C_P)))
    assert [(o.port, o.log_time_ns) for o in released] == [("tracked", t) for t in (1, 2, 3, 4)]
    assert released[3].payload.T == pytest.approx(f.T_C_P)  # the reinit pose replaces the held one
    st.process("color", 5, Image(f.color, "rgb8"))
    raw5 = list(st.process("depth", 5, Image(f.depth, "32FC1")))[0].payload
    assert raw5.T == pytest.approx(f.T_C_P, abs=1e-9)
    held = list(st.finish())
    assert [o.log_time_ns for o in held] == [5]


def test_foundationpose_config_errors(tmp_path: Path) -> None:
    scr = fp_scorer(tmp_path / "scorer_hwc.onnx", "hwc")
    params = {k: p.default for k, p in FoundationPoseTrackStage.params.items()}
    params.update(refiner=str(tmp_path / "refine_model.onnx"), scorer=str(scr))
    st = FoundationPoseTrackStage(params, StageContext("fp", np.random.default_rng(0), cache_dir=tmp_path))
    with pytest.raises(StageConfigError, match=r"refiner: .*refine_model\.onnx does not exist"):
        st.setup()
    bad = tmp_path / "bad.onnx"
    sam2_encoder(bad)
    params.update(refiner=str(bad))
    st = FoundationPoseTrackStage(params, StageContext("fp", np.random.default_rng(0), cache_dir=tmp_path))
    with pytest.raises(StageConfigError, match="input1/input2"):
        st.setup()
