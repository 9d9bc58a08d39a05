"""PLUS ``VolumeReconstruction`` configuration: read every attribute PLUS uses, report the rest.

``read_recon_config(path)`` parses a PlusConfiguration XML file: the ``CoordinateDefinitions`` transforms
(millimetres, kept in mm here because PLUS sequences are in mm) and the ``VolumeReconstruction`` element with
its ``HoleFilling`` elements, into :class:`PlusReconConfig`. Deprecated PLUS names are mapped as PLUS maps
them: ``FanAngles`` -> ``FanAnglesDeg``, ``FanOrigin`` -> ``FanOriginPixel``, ``FanDepth`` ->
``FanRadiusStopPixel``, ``Compounding="ON"|"OFF"`` and ``Calculation`` -> ``CompoundingMode``. Attributes PLUS
does not know are listed in ``unknown_attributes`` (the CLI prints them as a warning).
"""

from __future__ import annotations

import dataclasses
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError

KNOWN_ATTRIBUTES = {
    "ReferenceCoordinateFrame",
    "ImageCoordinateFrame",
    "OutputSpacing",
    "OutputOrigin",
    "OutputExtent",
    "ClipRectangleOrigin",
    "ClipRectangleSize",
    "FanAngles",
    "FanAnglesDeg",
    "FanOrigin",
    "FanOriginPixel",
    "FanDepth",
    "FanRadiusStartPixel",
    "FanRadiusStopPixel",
    "FanAnglesAutoDetectBrightnessThreshold",
    "FanAnglesAutoDetectFilterRadiusPixel",
    "EnableFanAnglesAutoDetect",
    "PixelRejectionThreshold",
    "SkipInterval",
    "Interpolation",
    "Optimization",
    "CompoundingMode",
    "Compounding",
    "Calculation",
    "NumberOfThreads",
    "FillHoles",
    "ImportanceMaskFilename",
}
_HOLE_TYPES = (
    "GAUSSIAN",
    "GAUSSIAN_ACCUMULATION",
    "STICK",
    "NEAREST_NEIGHBOR",
    "DISTANCE_WEIGHT_INVERSE",
    "GRADIENT_AWARE",
)


@dataclasses.dataclass
class HoleFillingElement:
    """One ``HoleFillingElement``: ``type`` plus its parameters (voxels)."""

    type: str
    size: int = 3
    stdev: float = 1.0
    min_ratio: float = 0.0
    stick_length_limit: int = 9
    number_of_sticks: int = 1


@dataclasses.dataclass
class PlusReconConfig:
    """What a PLUS ``VolumeReconstruction`` element asks for (PLUS units: mm, pixels, degrees)."""

    output_spacing: np.ndarray
    output_origin: np.ndarray | None = None
    output_extent: tuple[int, ...] | None = None
    clip_origin: tuple[float, float] | None = None
    clip_size: tuple[float, float] | None = None
    fan_angles_deg: tuple[float, float] = (0.0, 0.0)
    fan_origin_px: tuple[float, float] = (0.0, 0.0)
    fan_radius_start_px: float = 0.0
    fan_radius_stop_px: float = 500.0
    fan_auto_detect: bool = False
    pixel_rejection_threshold: float | None = None
    skip_interval: int = 1
    interpolation: str = "nearest"
    optimization: str = "FULL"
    compounding: str = "mean"
    number_of_threads: int = 0
    fill_holes: bool = False
    hole_filling: list[HoleFillingElement] = dataclasses.field(default_factory=list)
    image_frame: str = "Image"
    reference_frame: str = "Reference"
    coordinate_definitions: dict[tuple[str, str], np.ndarray] = dataclasses.field(default_factory=dict)
    unknown_attributes: list[str] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)


def _vec(el: ET.Element, name: str, n: int, path: Path, kind: type = float) -> list | None:
    text = el.get(name)
    if text is None:
        return None
    try:
        vals = [kind(float(x)) if kind is int else float(x) for x in text.split()]
    except ValueError:
        raise UserError(f"{path}: VolumeReconstruction {name}={text!r} is not a list of numbers") from None
    if len(vals) != n:
        raise UserError(f"{path}: VolumeReconstruction {name} has {len(vals)} values, expected {n}")
    return vals


def _num(el: ET.Element, name: str, path: Path, where: str = "VolumeReconstruction") -> float | None:
    text = el.get(name)
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        raise UserError(f"{path}: {where} {name}={text!r} is not a number") from None


def _matrix(text: str, path: Path, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split()], float)
    except ValueError:
        raise UserError(f"{path}: {what} Matrix is not 16 numbers") from None
    if v.size != 16:
        raise UserError(f"{path}: {what} Matrix has {v.size} numbers, expected 16")
    return v.reshape(4, 4)


def read_recon_config(path: str | Path) -> PlusReconConfig:
    """Parse a PLUS configuration file's coordinate definitions and ``VolumeReconstruction`` element."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: PLUS configuration file not found")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise UserError(f"{p}: not well-formed XML ({e})") from None
    coords: dict[tuple[str, str], np.ndarray] = {}
    for cd in root.iter("CoordinateDefinitions"):
        for t in cd.findall("Transform"):
            f, to, m = t.get("From"), t.get("To"), t.get("Matrix")
            if not f or not to or m is None:
                raise UserError(f"{p}: a CoordinateDefinitions Transform lacks From, To or Matrix")
            coords[(f, to)] = _matrix(m, p, f"Transform {f}To{to}")
    vr = next(root.iter("VolumeReconstruction"), None)
    if vr is None:
        raise UserError(f"{p}: no VolumeReconstruction element")
    spacing = _vec(vr, "OutputSpacing", 3, p)
    if spacing is None:
        raise UserError(f"{p}: VolumeReconstruction needs OutputSpacing (three numbers, mm)")
    cfg = PlusReconConfig(output_spacing=np.array(spacing, float), coordinate_definitions=coords)
    cfg.unknown_attributes = sorted(k for k in vr.attrib if k not in KNOWN_ATTRIBUTES)
    cfg.reference_frame = vr.get("ReferenceCoordinateFrame", "Reference")
    cfg.image_frame = vr.get("ImageCoordinateFrame", "Image")
    origin = _vec(vr, "OutputOrigin", 3, p)
    cfg.output_origin = None if origin is None else np.array(origin, float)
    extent = _vec(vr, "OutputExtent", 6, p, int)
    cfg.output_extent = None if extent is None else tuple(int(x) for x in extent)
    co, cs = _vec(vr, "ClipRectangleOrigin", 2, p), _vec(vr, "ClipRectangleSize", 2, p)
    cfg.clip_origin = None if co is None else (co[0], co[1])
    cfg.clip_size = None if cs is None else (cs[0], cs[1])
    for dep, new in (
        ("FanAngles", "FanAnglesDeg"),
        ("FanOrigin", "FanOriginPixel"),
        ("FanDepth", "FanRadiusStopPixel"),
    ):
        if vr.get(dep) is not None:
            cfg.warnings.append(f"{dep} is deprecated in PLUS; read as {new}")
    fa = _vec(vr, "FanAnglesDeg", 2, p) or _vec(vr, "FanAngles", 2, p)
    if fa is not None:
        cfg.fan_angles_deg = (fa[0], fa[1])
    fo = _vec(vr, "FanOriginPixel", 2, p) or _vec(vr, "FanOrigin", 2, p)
    if fo is not None:
        cfg.fan_origin_px = (fo[0], fo[1])
    rs = _num(vr, "FanRadiusStartPixel", p)
    cfg.fan_radius_start_px = 0.0 if rs is None else rs
    rstop = _num(vr, "FanRadiusStopPixel", p)
    if rstop is None:
        rstop = _num(vr, "FanDepth", p)
    cfg.fan_radius_stop_px = 500.0 if rstop is None else rstop
    cfg.fan_auto_detect = vr.get("EnableFanAnglesAutoDetect", "FALSE").upper() == "TRUE"
    if cfg.fan_auto_detect:
        cfg.warnings.append(
            "EnableFanAnglesAutoDetect is read but not implemented: the configured "
            "FanAnglesDeg are used as they are"
        )
    cfg.pixel_rejection_threshold = _num(vr, "PixelRejectionThreshold", p)
    si = _num(vr, "SkipInterval", p)
    cfg.skip_interval = max(1, int(si)) if si is not None else 1
    interp = vr.get("Interpolation", "NEAREST_NEIGHBOR").upper()
    if interp not in ("NEAREST_NEIGHBOR", "LINEAR"):
        raise UserError(f"{p}: Interpolation={interp!r}; PLUS knows NEAREST_NEIGHBOR and LINEAR")
    cfg.interpolation = "nearest" if interp == "NEAREST_NEIGHBOR" else "linear"
    opt = vr.get("Optimization", "FULL").upper()
    if opt not in ("FULL", "PARTIAL", "NONE"):
        raise UserError(f"{p}: Optimization={opt!r}; PLUS knows FULL, PARTIAL and NONE")
    cfg.optimization = opt
    cfg.compounding = _compounding(vr, p, cfg)
    nt = _num(vr, "NumberOfThreads", p)
    cfg.number_of_threads = int(nt) if nt is not None else 0
    fh = vr.get("FillHoles", "OFF").upper()
    if fh not in ("ON", "OFF"):
        raise UserError(f"{p}: FillHoles={fh!r}; expected ON or OFF")
    cfg.fill_holes = fh == "ON"
    if cfg.fill_holes:
        hf = vr.find("HoleFilling")
        if hf is None:
            raise UserError(f"{p}: FillHoles is ON but there is no HoleFilling element")
        cfg.hole_filling = [_hole_element(el, p, i) for i, el in enumerate(hf.findall("HoleFillingElement"))]
    return cfg


def _compounding(vr: ET.Element, p: Path, cfg: PlusReconConfig) -> str:
    mode = vr.get("CompoundingMode")
    if mode is not None:
        m = mode.upper()
        table = {"LATEST": "latest", "MEAN": "mean", "MAXIMUM": "maximum"}
        if m == "IMPORTANCE_MASK" or m == "IMPORTANCEMASK":
            raise UserError(
                f"{p}: CompoundingMode={mode} (importance mask) is not supported; use LATEST, MEAN or MAXIMUM"
            )
        if m not in table:
            raise UserError(f"{p}: CompoundingMode={mode!r}; expected LATEST, MEAN or MAXIMUM")
        return table[m]
    calc, comp = vr.get("Calculation"), vr.get("Compounding")
    if calc is not None or comp is not None:
        cfg.warnings.append("Compounding/Calculation are deprecated in PLUS; use CompoundingMode")
    if calc is not None and calc.upper() == "MAXIMUM":
        return "maximum"
    if comp is not None and comp.upper() == "OFF":
        return "latest"
    if calc is None and comp is None:
        cfg.warnings.append("CompoundingMode is not set; assuming MEAN, as PLUS does")
    return "mean"


def _hole_element(el: ET.Element, p: Path, i: int) -> HoleFillingElement:
    t = (el.get("Type") or "").upper()
    where = f"HoleFillingElement[{i}]"
    if t not in _HOLE_TYPES:
        raise UserError(f"{p}: {where} Type={el.get('Type')!r}; expected one of {', '.join(_HOLE_TYPES)}")
    e = HoleFillingElement(type=t)

    def need(name: str) -> float:
        v = _num(el, name, p, where)
        if v is None:
            raise UserError(f"{p}: {where} of Type {t} needs a {name} attribute")
        return v

    if t in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION"):
        e.stdev = need("Stdev")
    if t in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION", "NEAREST_NEIGHBOR", "DISTANCE_WEIGHT_INVERSE"):
        e.size = int(need("Size"))
        e.min_ratio = need("MinimumKnownVoxelsRatio")
    if t == "STICK":
        e.stick_length_limit = int(need("StickLengthLimit"))
        e.number_of_sticks = int(need("NumberOfSticksToUse"))
    if t == "GRADIENT_AWARE":
        s = _num(el, "Size", p, where)
        e.size = int(s) if s is not None else 9
    return e


def image_to_reference(
    config: PlusReconConfig, per_frame: dict[str, tuple[np.ndarray, np.ndarray]], n_frames: int
) -> tuple[np.ndarray, np.ndarray]:
    """Chain ``ImageToReference`` for every frame, transform-repository style.

    Parameters
    ----------
    config : PlusReconConfig
        Supplies the fixed ``CoordinateDefinitions`` and the image / reference frame names.
    per_frame : dict
        ``"ProbeToTracker" -> ((N, 4, 4) mm, (N,) bool valid)`` from the sequence.
    n_frames : int

    Returns
    -------
    (T, valid)
        (N, 4, 4) mm image-to-reference matrices and (N,) bool (every per-frame link on the path valid).
        PLUS's chain for the usual names is ``ReferenceToTracker^-1 * ProbeToTracker * ImageToProbe``.
    """
    edges: dict[str, list[tuple[str, np.ndarray, np.ndarray]]] = {}

    def add(a: str, b: str, T: np.ndarray, ok: np.ndarray) -> None:
        # T maps a -> b; store both directions.
        edges.setdefault(a, []).append((b, T, ok))
        edges.setdefault(b, []).append((a, np.linalg.inv(T), ok))

    for (a, b), T in config.coordinate_definitions.items():
        add(a, b, np.broadcast_to(T, (n_frames, 4, 4)), np.ones(n_frames, bool))
    for name, (T, ok) in per_frame.items():
        m = re.match(r"^(.+?)To([A-Z].*)$", name)
        if m is None:
            continue
        a, b = m.group(1), m.group(2)
        if (a, b) in config.coordinate_definitions:
            continue
        add(a, b, np.asarray(T, float), np.asarray(ok, bool))
    src, dst = config.image_frame, config.reference_frame
    # Breadth-first search for the shortest chain of links.
    frontier = [(src, np.broadcast_to(np.eye(4), (n_frames, 4, 4)), np.ones(n_frames, bool))]
    seen = {src}
    while frontier:
        nxt = []
        for node, T, ok in frontier:
            if node == dst:
                return np.array(T), ok
            for b, Tab, okab in edges.get(node, []):
                if b not in seen:
                    seen.add(b)
                    nxt.append((b, np.einsum("nij,njk->nik", Tab, T), ok & okab))
        frontier = nxt
    known = sorted(edges)
    raise UserError(
        f"cannot chain {src}To{dst} from the configuration's CoordinateDefinitions and the sequence's "
        f"transforms (frames known: {', '.join(known) or 'none'})"
    )
