"""Synthetic N-wire calibration data with known truth (helpers for the calibration tests), and their checks.

A phantom with N-wires in the Phantom frame, a known ImageToProbe (pixels -> mm) and random probe poses
whose image planes cut the wires; dots are the exact wire/plane intersections, rendered as Gaussian blobs
on speckle so that the real segmentation runs on them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mlrecon.calib.nwire import NWireGeometry
from mlrecon.io.plus_config import NWirePattern, PhantomDefinition, Wire
from mlrecon.io.plus_sequence import PlusSequence, format_matrix

SPACING = 0.1  # mm per pixel of the synthetic image
W, H = 480, 360
CLIP = (20, 20, 440, 320)


def phantom(layers: tuple[float, ...] = (20.0, 10.0, 0.0), shift: float = 0.0) -> PhantomDefinition:
    """N-wires like fCal's (x 30..60 mm, y 0..40 mm), one per z layer; ``shift`` moves the diagonals."""
    pats = []
    for k, z in enumerate(layers):
        a, b = (55.0 - shift, 35.0 + shift) if k % 2 == 0 else (35.0 + shift, 55.0 - shift)
        pats.append(
            NWirePattern(
                (
                    Wire(f"{3 * k + 1}", np.array([30.0, 0, z]), np.array([30.0, 40, z])),
                    Wire(f"{3 * k + 2}", np.array([a, 0, z]), np.array([b, 40, z])),
                    Wire(f"{3 * k + 3}", np.array([60.0, 0, z]), np.array([60.0, 40, z])),
                )
            )
        )
    return PhantomDefinition(pats)


def phantom_xml(ph: PhantomDefinition, t_ref_phantom: np.ndarray, clip: tuple[int, int, int, int]) -> str:
    """A PLUS configuration holding ``ph``, PhantomToReference and segmentation parameters."""
    pats = "".join(
        '<Pattern Type="NWire">'
        + "".join(
            f'<Wire Name="{w.name}" EndPointFront="{" ".join(map(str, w.front))}" '
            f'EndPointBack="{" ".join(map(str, w.back))}"/>'
            for w in p.wires
        )
        + "</Pattern>"
        for p in ph.patterns
    )
    m = " ".join(repr(float(v)) for v in t_ref_phantom.ravel())
    return (
        '<PlusConfiguration version="2.1"><CoordinateDefinitions>'
        f'<Transform From="Phantom" To="Reference" Matrix="{m}"/></CoordinateDefinitions>'
        f'<Segmentation ApproximateSpacingMmPerPixel="{SPACING}" MorphologicalOpeningCircleRadiusMm="0.27" '
        'MorphologicalOpeningBarSizeMm="2.0" '
        f'ClipRectangleOrigin="{clip[0]} {clip[1]}" ClipRectangleSize="{clip[2]} {clip[3]}" '
        'MaxLinePairDistanceErrorPercent="10" AngleToleranceDegrees="10" MaxAngleDifferenceDegrees="10" '
        'MinThetaDegrees="-70" MaxThetaDegrees="70" MaxLineShiftMm="10.0" ThresholdImagePercent="10" '
        'CollinearPointsMaxDistanceFromLineMm="0.6" NumberOfMaximumFiducialPointCandidates="20"/>'
        f'<PhantomDefinition><Description Name="synthetic" Type="Multi-N"/><Geometry>{pats}</Geometry>'
        "</PhantomDefinition></PlusConfiguration>"
    )


def true_image_to_probe() -> np.ndarray:
    """A plausible ImageToProbe (pixels -> mm): rotation, SPACING mm pixels, offset."""
    r = Rotation.from_euler("xyz", [1.5, -2.0, 91.0], degrees=True).as_matrix()
    t = np.eye(4)
    t[:3, 0] = r[:, 0] * SPACING
    t[:3, 1] = r[:, 1] * SPACING
    t[:3, 2] = r[:, 2] * SPACING
    t[:3, 3] = [11.0, 48.0, -0.5]
    return t


T_REF_PHANTOM = np.array(
    [[0.0, 0.0, -1.0, 15.0], [-1.0, 0.0, 0.0, -25.0], [0.0, 1.0, 0.0, -40.0], [0.0, 0.0, 0.0, 1.0]]
)


def frame_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 4, 4)`` T_Phantom_Image (pixels -> mm): planes near y = 10..30 mm, tilted up to ~8 degrees."""
    out = np.zeros((n, 4, 4))
    base = np.column_stack([[-1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]])  # u -> -x, v -> -z, normal -y (proper)
    for i in range(n):
        rot = Rotation.from_euler("xyz", rng.uniform(-8, 8, 3), degrees=True).as_matrix() @ base
        centre = np.array([45.0, rng.uniform(12, 28), 10.0]) + rng.uniform(-2, 2, 3) * [1, 0, 1]
        t = np.eye(4)
        t[:3, :3] = rot * SPACING
        t[:3, 3] = centre - rot[:, 0] * SPACING * W / 2 - rot[:, 1] * SPACING * H / 2
        out[i] = t
    return out


def intersect_dots(geometry: NWireGeometry, t_phantom_image: np.ndarray) -> np.ndarray:
    """``(F, n, 3, 2)`` exact pixel positions where each image plane cuts each wire."""
    o, d = geometry.wire_lines()
    f = len(t_phantom_image)
    out = np.zeros((f, len(o), 2))
    for k in range(f):
        inv = np.linalg.inv(t_phantom_image[k])
        a = inv[:3, :3] @ o.T + inv[:3, 3:4]  # wire origins in image coordinates (px, z in px)
        b = inv[:3, :3] @ d.T
        s = -a[2] / b[2]
        out[k] = (a[:2] + s * b[:2]).T
    return out.reshape(f, geometry.n_patterns, 3, 2)


def render(
    dots_px: np.ndarray, rng: np.random.Generator, sigma: float = 2.2, amp: float = 220.0
) -> np.ndarray:
    """``(H, W)`` uint8 frame: speckle background plus a Gaussian blob at every dot."""
    img = rng.gamma(2.0, 6.0, (H, W))
    yy, xx = np.mgrid[0:H, 0:W]
    for u, v in dots_px.reshape(-1, 2):
        x0, x1 = int(max(0, u - 12)), int(min(W, u + 13))
        y0, y1 = int(max(0, v - 12)), int(min(H, v + 13))
        g = amp * np.exp(-((xx[y0:y1, x0:x1] - u) ** 2 + (yy[y0:y1, x0:x1] - v) ** 2) / (2 * sigma**2))
        img[y0:y1, x0:x1] += g
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_sequence(
    n: int, seed: int, layers: tuple[float, ...] = (20.0, 10.0, 0.0), blank: tuple[int, ...] = ()
) -> tuple[PlusSequence, np.ndarray, NWireGeometry, np.ndarray]:
    """A PLUS-like N-wire sequence with ProbeToTracker / ReferenceToTracker transforms.

    Returns
    -------
    seq, true_dots ``(n, k, 3, 2)``, geometry, true ImageToProbe ``(4, 4)``.
    """
    rng = np.random.default_rng(seed)
    ph = phantom(layers)
    g = NWireGeometry.from_phantom(ph)
    t_pi = true_image_to_probe()
    t_ph_img = frame_poses(n, rng)
    dots = intersect_dots(g, t_ph_img)
    t_ref_tracker = np.eye(4)
    t_ref_tracker[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    t_ref_tracker[:3, 3] = [100.0, -20.0, 300.0]
    imgs = np.zeros((n, H, W), np.uint8)
    fields = []
    for i in range(n):
        imgs[i] = render(dots[i], rng) if i not in blank else rng.gamma(2.0, 6.0, (H, W)).astype(np.uint8)
        t_ph_probe = t_ph_img[i] @ np.linalg.inv(t_pi)
        t_ref_probe = T_REF_PHANTOM @ t_ph_probe
        t_tracker_probe = np.linalg.inv(t_ref_tracker) @ t_ref_probe
        fields.append(
            {
                "ProbeToTrackerTransform": format_matrix(t_tracker_probe),
                "ProbeToTrackerTransformStatus": "OK",
                "ReferenceToTrackerTransform": format_matrix(np.linalg.inv(t_ref_tracker)),
                "ReferenceToTrackerTransformStatus": "OK",
                "Timestamp": f"{10 + 0.1 * i:.6f}",
                "ImageStatus": "OK",
            }
        )
    header = {"ElementSpacing": "1 1 1", "UltrasoundImageOrientation": "MF", "Kinds": "domain domain list"}
    return PlusSequence(imgs, fields, header), dots, g, t_pi


def corner_distance_mm(a: np.ndarray, b: np.ndarray, corners: np.ndarray | None = None) -> np.ndarray:
    """Distances (mm) between two ImageToProbe at the image corners."""
    c = corners if corners is not None else np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], float)
    h = np.column_stack([c, np.zeros(len(c)), np.ones(len(c))])
    return np.linalg.norm((h @ a.T - h @ b.T)[:, :3], axis=1)


# ---------------------------------------------------------------------------------------------- checks


def test_intersections_lie_on_wires() -> None:
    rng = np.random.default_rng(0)
    g = NWireGeometry.from_phantom(phantom())
    t = frame_poses(3, rng)
    dots = intersect_dots(g, t)
    o, d = g.wire_lines()
    pts = np.einsum(
        "fij,fkj->fki",
        t,
        np.concatenate([dots.reshape(3, -1, 2), np.zeros((3, 9, 1)), np.ones((3, 9, 1))], -1),
    )
    r = pts[..., :3] - o
    off = r - (r * d).sum(-1, keepdims=True) * d
    assert np.abs(off).max() < 1e-9
    # Middle-wire points from the alpha ratio are the diagonal's exact intersections.
    mid = g.middle_points_phantom(dots)
    np.testing.assert_allclose(mid, pts[:, 1::3, :3], atol=1e-9)


def test_synthetic_probe_poses_are_rotations() -> None:
    from mlrecon.calib.fcal import relative_transform

    seq, _, _, _ = synthetic_sequence(3, 0)
    t, ok = relative_transform(seq, "Probe", "Reference")
    assert ok.all() and np.allclose(np.linalg.det(t[:, :3, :3]), 1.0)
