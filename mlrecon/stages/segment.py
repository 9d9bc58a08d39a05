"""Probe segmenters: ``segment.reference`` (default, no weights) and ``segment.sam2`` (ONNX, user weights)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.render.mesh import Mesh
from mlrecon.render.rasterizer import render
from mlrecon.runtime.messages import CameraInfo, Image, Pose
from mlrecon.runtime.stage import (
    REQUIRED,
    InputPort,
    Out,
    OutputPort,
    Param,
    Stage,
    StageConfigError,
    register_stage,
)
from mlrecon.track.appearance import ReferenceAppearance, SegmentParams
from mlrecon.track.probe_model import TimeBuffer, param_values, probe_mesh_from_context
from mlrecon.track.view_model import view_pose

# Default reference viewpoints (model frame, from the model centre towards the camera): the two sides of
# the head seen from above the handle, as a user would photograph a probe lying in front of the camera.
REFERENCE_DIRECTIONS = (np.array([0.35, 0.75, -0.55]), np.array([-0.35, -0.75, -0.55]))


def render_references(mesh: Mesh, n: int = 2, size: int = 320) -> list[tuple[np.ndarray, np.ndarray]]:
    """K reference (image, mask) pairs rendered from the mesh (its face colours, headlight shading)."""
    dims = mesh.vertices.max(0) - mesh.vertices.min(0)
    center = 0.5 * (mesh.vertices.max(0) + mesh.vertices.min(0))
    dist = 0.45
    f = 0.8 * size * dist / float(np.linalg.norm(dims))
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    out = []
    dirs = list(REFERENCE_DIRECTIONS)
    while len(dirs) < n:  # more references: spread around the handle axis
        a = 2 * np.pi * len(dirs) / n
        dirs.append(np.array([0.8 * np.cos(a), 0.8 * np.sin(a), -0.55]))
    for d in dirs[:n]:
        d = d / np.linalg.norm(d)
        r = render(mesh, view_pose(d, center, dist), K, size, size)
        out.append((r.color, r.mask.astype(np.uint8) * 255))
    return out


def segment_params_for(mesh: Mesh, **kw: Any) -> SegmentParams:
    """``SegmentParams(**kw)`` sized for ``mesh``: its bounding-box diagonal (``object_size_m``) and
    dimensions (``object_dims_m``), in metres."""
    dims = mesh.vertices.max(0) - mesh.vertices.min(0)
    d0, d1, d2 = (float(x) for x in dims)
    return SegmentParams(object_size_m=float(np.linalg.norm(dims)), object_dims_m=(d0, d1, d2), **kw)


def load_image(path: Path, what: str) -> np.ndarray:
    """Read a reference image or mask (.npy, or .png / .jpg through Pillow where installed)."""
    if not path.is_file():
        raise StageConfigError(f"{what}: {path} is not a file")
    if path.suffix.lower() == ".npy":
        return np.asarray(np.load(path, allow_pickle=False))
    try:
        from PIL import Image as PILImage
    except ImportError:
        raise StageConfigError(f"{what}: {path} is not .npy and Pillow is not installed to read it") from None
    with PILImage.open(path) as im:
        return np.asarray(im.convert("RGB") if what.endswith("images") else im.convert("L"))


@register_stage("segment.reference")
class ReferenceSegmenter(Stage):
    """Segment the probe in each (cadenced) RGB-D frame with no click, from K reference images of the probe
    with masks: a colour model of the probe in normalised colour space against a background model learnt
    online, gated by depth above the table plane (see :mod:`mlrecon.track.appearance`). Without reference
    files the K references are rendered from the probe mesh (``probe.mesh`` setting)."""

    @property
    def pv(self) -> dict[str, Any]:
        return param_values(self)

    inputs = {
        "color": InputPort(Image, "RGB frames (rgb8)", cadence_hz=3.0),
        "depth": InputPort(Image, "depth (32FC1, metres), same log times as color"),
        "calibration": InputPort(CameraInfo, "camera intrinsics"),
        "pose": InputPort(
            Pose,
            "tracked pose T_C_P: the probe is the piece in its projected box (as segment.sam2's prompt)",
            optional=True,
        ),
    }
    outputs = {"mask": OutputPort(Image, "probe mask (mono8, 0/255)")}
    params = {
        "reference_images": Param(list, [], "reference RGB images (.npy or .png); empty = render from mesh"),
        "reference_masks": Param(list, [], "their probe masks (.npy or .png, non-zero = probe)"),
        "n_references": Param(int, 2, "K, references rendered from the mesh when no files are given", min=1),
        "downsample": Param(int, 2, "segment at 1/downsample resolution (mask is upsampled)", min=1, max=8),
        "prior": Param(float, 0.1, "prior probability of a pixel being probe", min=1e-4, max=0.9),
        "min_height_m": Param(float, 0.008, "least height above the table plane, metres", min=0.0),
        "use_depth": Param(bool, True, "gate the colour model by depth above the table plane"),
        "d_min": Param(float, 0.1, "nearest valid depth, metres", min=0.0),
        "d_max": Param(float, 2.0, "farthest valid depth, metres", min=0.0),
        "grow_px": Param(
            int,
            8,
            "grow the chosen probe pieces by up to this many pixels (at the downsampled size) into touching "
            "probe-coloured pixels without depth or above the table (the opening's edges); 0 = off",
            min=0,
        ),
        "pose_max_age_s": Param(
            float,
            0.5,
            "a tracked pose anchors the mask (its projected box picks the probe's piece) for this long, s",
            min=0.0,
        ),
        "box_margin_px": Param(float, 10.0, "margin around the pose's projected box, pixels", min=0.0),
    }

    def setup(self) -> None:
        imgs, masks = self.pv["reference_images"], self.pv["reference_masks"]
        mesh = probe_mesh_from_context(self.context)
        if len(imgs) != len(masks):
            raise StageConfigError(
                f"reference_images has {len(imgs)} files but reference_masks has {len(masks)}; give one mask "
                "per image"
            )
        if imgs:
            refs = []
            for pi, pm in zip(imgs, masks, strict=True):
                img = load_image(self.context.resolve_path(pi), "reference_images")
                m = load_image(self.context.resolve_path(pm), "reference_masks")
                if img.ndim != 3 or img.shape[2] != 3 or m.shape[:2] != img.shape[:2]:
                    raise StageConfigError(
                        f"reference_images: {pi} must be HxWx3 with a HxW mask {pm}, got {img.shape} and "
                        f"{m.shape}"
                    )
                refs.append((img.astype(np.uint8), m))
        else:
            refs = render_references(mesh, int(self.pv["n_references"]))
        p = segment_params_for(
            mesh,
            prior=float(self.pv["prior"]),
            min_height_m=float(self.pv["min_height_m"]),
            use_depth=bool(self.pv["use_depth"]),
            d_min=float(self.pv["d_min"]),
            d_max=float(self.pv["d_max"]),
            grow_px=int(self.pv["grow_px"]),
        )
        try:
            self.model = ReferenceAppearance(refs, p, seed=int(self.context.rng.integers(1 << 31)))
        except ValueError as e:
            raise StageConfigError(f"reference_masks: {e}") from None
        self.K: np.ndarray | None = None
        self.mesh = mesh
        self.pose: tuple[int, Pose] | None = None  # the latest tracked pose and its log time
        self.depths = TimeBuffer(8)
        self.pending: dict[int, Image] = {}

    def anchor_box(self, t: int, width: int, height: int) -> np.ndarray | None:
        """The projected box (x0, y0, x1, y1, pixels of a ``width`` x ``height`` frame) of the latest valid
        tracked pose if it is at most ``pose_max_age_s`` older than log time ``t`` (ns), else None."""
        from mlrecon.track.projection import projected_box

        if self.pose is None or self.K is None:
            return None
        tp, pose = self.pose
        if not pose.valid or abs(t - tp) * 1e-9 > float(self.pv["pose_max_age_s"]):
            return None
        T = np.asarray(pose.T, float)
        return projected_box(self.mesh.vertices, T, self.K, width, height, float(self.pv["box_margin_px"]))

    def segment(self, color: np.ndarray, depth: np.ndarray, box: np.ndarray | None = None) -> np.ndarray:
        """(H, W) uint8 0/255 mask of one frame; ``box`` (x0, y0, x1, y1) in its pixels, optional: where
        the tracked pose expects the probe (:meth:`anchor_box`)."""
        s = int(self.pv["downsample"])
        H, W = color.shape[:2]
        K = None
        if self.K is not None:
            K = self.K.copy()
            K[:2] /= s  # pixel centres at integers: u_small = u / s
        small_box = None if box is None else np.asarray(box, float) / s
        m = self.model.segment(color[::s, ::s], depth[::s, ::s], K, small_box)
        if s > 1:
            m = np.repeat(np.repeat(m, s, axis=0), s, axis=1)[:H, :W]
            if m.shape != (H, W):
                full = np.zeros((H, W), bool)
                full[: m.shape[0], : m.shape[1]] = m
                m = full
        return m.astype(np.uint8) * 255

    def _try(self, t: int) -> list[Out]:
        c, d = self.pending.get(t), self.depths.get(t)
        if c is None or not isinstance(d, Image):
            return []
        del self.pending[t]
        box = self.anchor_box(t, c.data.shape[1], c.data.shape[0])
        return [Out("mask", t, Image(self.segment(c.data, d.data, box), "mono8", c.frame_id or "camera"))]

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            return []
        if port == "pose":
            self.pose = (t, payload)
            return []
        if port == "depth":
            self.depths.put(t, payload)
        else:
            self.pending[t] = payload
            for k in [k for k in self.pending if k < t - 2_000_000_000]:
                del self.pending[k]
        return self._try(t)


@register_stage("segment.sam2")
class Sam2Segmenter(Stage):
    """Segment the probe with SAM 2 (user-supplied encoder / decoder ONNX files in samexporter's layout),
    prompted with the box of the probe mesh projected at the latest tracked pose; without a tracked pose
    (the first frame, a lost track) with the box of the reference appearance model's mask."""

    inputs = {
        "color": InputPort(Image, "RGB frames (rgb8)", cadence_hz=3.0),
        "depth": InputPort(Image, "depth (32FC1, metres), for the reference model's first prompt"),
        "calibration": InputPort(CameraInfo, "camera intrinsics"),
        "pose": InputPort(Pose, "tracked pose T_C_P for the prompt box", optional=True),
    }
    outputs = {"mask": OutputPort(Image, "probe mask (mono8, 0/255)")}
    params = {
        "encoder": Param(str, REQUIRED, "SAM 2 image encoder ONNX file", path=True),
        "decoder": Param(str, REQUIRED, "SAM 2 mask decoder ONNX file", path=True),
        "box_margin_px": Param(float, 10.0, "margin added around the prompt box, pixels", min=0.0),
        "min_iou": Param(
            float, 0.0, "masks whose predicted IoU is lower are emitted empty", min=0.0, max=1.0
        ),
    }

    @property
    def pv(self) -> dict[str, Any]:
        return param_values(self)

    def setup(self) -> None:
        from mlrecon.track.sam2 import Sam2

        self.model = Sam2(
            self.context.resolve_path(self.pv["encoder"]), self.context.resolve_path(self.pv["decoder"])
        )
        self.mesh = probe_mesh_from_context(self.context)
        self.reference = ReferenceAppearance(
            render_references(self.mesh),
            segment_params_for(self.mesh),
            seed=int(self.context.rng.integers(1 << 31)),
        )
        self.K: np.ndarray | None = None
        self.size = (0, 0)
        self.pose: Pose | None = None
        self.depths = TimeBuffer(8)
        self.pending: dict[int, Image] = {}

    def prompt_box(self, color: np.ndarray, depth: np.ndarray) -> np.ndarray | None:
        """The prompt box (x0, y0, x1, y1) for one frame (see the class docstring)."""
        from mlrecon.track.projection import projected_box
        from mlrecon.track.sam2 import mask_box

        H, W = color.shape[:2]
        m = float(self.pv["box_margin_px"])
        if self.pose is not None and self.pose.valid and self.K is not None:
            b = projected_box(self.mesh.vertices, np.asarray(self.pose.T, float), self.K, W, H, m)
            if b is not None:
                return b
        return mask_box(self.reference.segment(color, depth, self.K), m)

    def _try(self, t: int) -> list[Out]:
        c, d = self.pending.get(t), self.depths.get(t)
        if c is None or not isinstance(d, Image):
            return []
        del self.pending[t]
        box = self.prompt_box(c.data, d.data)
        if box is None:
            mask = np.zeros(c.data.shape[:2], bool)
        else:
            mask, score = self.model.segment(c.data, box)
            if score < float(self.pv["min_iou"]):
                mask[:] = False
        return [Out("mask", t, Image(mask.astype(np.uint8) * 255, "mono8", c.frame_id or "camera"))]

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        t = log_time_ns
        if port == "calibration":
            self.K = np.asarray(payload.K, float)
            return []
        if port == "pose":
            self.pose = payload
            return []
        if port == "depth":
            self.depths.put(t, payload)
        else:
            self.pending[t] = payload
        return self._try(t)
