"""PLUS toolkit configuration XML (``PlusDeviceSet_*.xml``): the parts MLRecon uses.

* ``CoordinateDefinitions``: ``<Transform From= To= Matrix= Error= Date=>`` -> 4x4 millimetre matrices.
* ``PhantomDefinition``: N-wire patterns (wire end points in the Phantom frame, mm) and landmarks.
* ``Segmentation``: the wire segmentation parameters (attributes parsed to numbers where they are numbers).
* ``VolumeReconstruction``: its raw attributes as strings (and its child elements).

:func:`transform_element` / :func:`write_calibration` write a calibration result back as a PLUS
``<Transform From="Image" To="Probe" Matrix=... Error=... Date=...>`` element.
"""

from __future__ import annotations

import datetime as _dt
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError


@dataclass(frozen=True)
class Wire:
    """One wire of a phantom: name and its two end points in the Phantom frame, ``(3,)`` float64 mm."""

    name: str
    front: np.ndarray
    back: np.ndarray


@dataclass(frozen=True)
class NWirePattern:
    """An N-wire pattern: three wires, the middle one diagonal between the two parallel outer ones."""

    wires: tuple[Wire, Wire, Wire]
    type: str = "NWire"


@dataclass
class PhantomDefinition:
    """``PhantomDefinition``: N-wire patterns in their order in the file, landmarks and description."""

    patterns: list[NWirePattern]
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    description: dict[str, str] = field(default_factory=dict)

    def wire_endpoints(self) -> np.ndarray:
        """``(n_patterns, 3, 2, 3)`` float64 mm: pattern, wire, (front, back), xyz in the Phantom frame."""
        return np.array([[[w.front, w.back] for w in p.wires] for p in self.patterns], float)


@dataclass
class PlusConfig:
    """The parts of a PLUS configuration that MLRecon uses.

    Attributes
    ----------
    coordinate_definitions : dict
        ``(from, to) -> (4, 4)`` float64 matrix in mm mapping points in ``from`` to ``to``.
    transform_attributes : dict
        ``(from, to) -> {attribute: value}`` raw attributes of each Transform element (Error, Date, ...).
    volume_reconstruction : dict
        Raw attributes of ``<VolumeReconstruction>`` (empty if absent).
    volume_reconstruction_children : list
        ``(tag, attributes)`` of every element under ``<VolumeReconstruction>`` (e.g. HoleFillingElement).
    segmentation : dict
        Attributes of ``<Segmentation>``: numbers as float or float arrays, the rest as strings.
    phantom : PhantomDefinition or None
        None when the file has no ``PhantomDefinition``.
    root : ET.Element
        The parsed document, for anything else.
    path : Path or None
    """

    coordinate_definitions: dict[tuple[str, str], np.ndarray]
    transform_attributes: dict[tuple[str, str], dict[str, str]]
    volume_reconstruction: dict[str, str]
    volume_reconstruction_children: list[tuple[str, dict[str, str]]]
    segmentation: dict[str, object]
    phantom: PhantomDefinition | None
    root: ET.Element
    path: Path | None = None

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "<config>"

    def transform(self, frm: str, to: str) -> np.ndarray:
        """``(4, 4)`` mm matrix ``frm -> to``, inverting a stored ``to -> frm`` where needed.

        Chains through the other definitions (breadth-first) when there is no direct one.

        Raises
        ------
        UserError
            If no chain of CoordinateDefinitions links the two frames.
        """
        if frm == to:
            return np.eye(4)
        edges: dict[str, list[tuple[str, np.ndarray]]] = {}
        for (a, b), m in self.coordinate_definitions.items():
            edges.setdefault(a, []).append((b, m))
            edges.setdefault(b, []).append((a, np.linalg.inv(m)))
        frontier: list[tuple[str, np.ndarray]] = [(frm, np.eye(4))]
        seen = {frm}
        while frontier:
            nxt: list[tuple[str, np.ndarray]] = []
            for node, m in frontier:
                for other, e in edges.get(node, []):
                    if other in seen:
                        continue
                    total = e @ m
                    if other == to:
                        return total
                    seen.add(other)
                    nxt.append((other, total))
            frontier = nxt
        raise UserError(f"{self.name}: CoordinateDefinitions has no Transform linking {frm} to {to}")

    def require_phantom(self) -> PhantomDefinition:
        if self.phantom is None:
            raise UserError(f"{self.name} has no PhantomDefinition element (the N-wire geometry is needed)")
        return self.phantom

    def element_attributes(self, tag: str) -> dict[str, str]:
        """Attributes of the first element named ``tag`` anywhere in the file (empty if none)."""
        el = self.root.find(f".//{tag}")
        return dict(el.attrib) if el is not None else {}


def parse_numbers(text: str, what: str, n: int | None = None) -> np.ndarray:
    """Whitespace-separated numbers -> float64 array; ``what`` names the field in the error sentence."""
    try:
        vals = np.array([float(v) for v in text.replace(",", " ").split()], float)
    except ValueError as e:
        raise UserError(f"{what} is {text.strip()[:60]!r}, expected numbers") from e
    if n is not None and vals.size != n:
        raise UserError(f"{what} has {vals.size} numbers, expected {n}")
    if not np.all(np.isfinite(vals)):
        raise UserError(f"{what} holds a non-finite number")
    return vals


def _value(text: str) -> object:
    parts = text.split()
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        return text
    if len(nums) == 1:
        return nums[0]
    return np.array(nums) if nums else text


def read_config(path: str | Path) -> PlusConfig:
    """Read a PLUS configuration XML file.

    Parameters
    ----------
    path : path
        ``PlusDeviceSet_*.xml``.

    Returns
    -------
    PlusConfig

    Raises
    ------
    UserError
        Missing file, XML syntax error, or a malformed Transform matrix / wire end point.
    """
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError as e:
        raise UserError(f"{p}: no such PLUS configuration file") from e
    except IsADirectoryError as e:
        raise UserError(f"{p} is a directory, expected a PLUS configuration XML file") from e
    return parse_config(text, name=str(p), path=p)


def parse_config(text: bytes | str, name: str = "<config>", path: Path | None = None) -> PlusConfig:
    """Parse PLUS configuration XML already in memory (see :func:`read_config`)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise UserError(f"{name} is not well-formed XML ({e})") from e

    coords: dict[tuple[str, str], np.ndarray] = {}
    tattrs: dict[tuple[str, str], dict[str, str]] = {}
    for cd in root.iter("CoordinateDefinitions"):
        for t in cd.findall("Transform"):
            frm, to = t.get("From"), t.get("To")
            if not frm or not to:
                raise UserError(f"{name}: a CoordinateDefinitions Transform lacks its From or To attribute")
            mtext = t.get("Matrix")
            if mtext is None:
                raise UserError(f"{name}: Transform From={frm} To={to} has no Matrix attribute")
            m = parse_numbers(mtext, f"{name}: Transform From={frm} To={to} Matrix", 16).reshape(4, 4)
            coords[(frm, to)] = m
            tattrs[(frm, to)] = dict(t.attrib)

    vr = root.find(".//VolumeReconstruction")
    vr_attrs = dict(vr.attrib) if vr is not None else {}
    vr_children = [(c.tag, dict(c.attrib)) for c in vr.iter() if c is not vr] if vr is not None else []

    seg_el = root.find(".//Segmentation")
    seg = {k: _value(v) for k, v in seg_el.attrib.items()} if seg_el is not None else {}

    phantom = None
    pd = root if root.tag == "PhantomDefinition" else root.find(".//PhantomDefinition")
    if pd is not None:
        phantom = _parse_phantom(pd, name)
    return PlusConfig(coords, tattrs, vr_attrs, vr_children, seg, phantom, root, path)


def _parse_phantom(pd: ET.Element, name: str) -> PhantomDefinition:
    desc_el = pd.find("Description")
    desc = dict(desc_el.attrib) if desc_el is not None else {}
    patterns: list[NWirePattern] = []
    geom = pd.find("Geometry")
    if geom is None:
        raise UserError(f"{name}: PhantomDefinition has no Geometry element")
    for k, pat in enumerate(geom.findall("Pattern")):
        ptype = pat.get("Type", "NWire")
        wires: list[Wire] = []
        for w in pat.findall("Wire"):
            wname = w.get("Name", f"pattern{k}_wire{len(wires)}")
            ef, eb = w.get("EndPointFront"), w.get("EndPointBack")
            if ef is None or eb is None:
                raise UserError(
                    f"{name}: PhantomDefinition wire {wname!r} lacks EndPointFront or EndPointBack"
                )
            wires.append(
                Wire(
                    wname,
                    parse_numbers(ef, f"{name}: wire {wname!r} EndPointFront", 3),
                    parse_numbers(eb, f"{name}: wire {wname!r} EndPointBack", 3),
                )
            )
        if ptype != "NWire":
            raise UserError(
                f"{name}: PhantomDefinition Pattern {k} has Type {ptype!r}, only NWire is supported"
            )
        if len(wires) != 3:
            raise UserError(f"{name}: PhantomDefinition NWire pattern {k} has {len(wires)} wires, expected 3")
        patterns.append(NWirePattern((wires[0], wires[1], wires[2]), ptype))
    if not patterns:
        raise UserError(f"{name}: PhantomDefinition has no NWire Pattern")
    landmarks: dict[str, np.ndarray] = {}
    lms = geom.find("Landmarks")
    if lms is not None:
        for lm in lms.findall("Landmark"):
            lname = lm.get("Name", f"#{len(landmarks) + 1}")
            pos = lm.get("Position")
            if pos is not None:
                landmarks[lname] = parse_numbers(pos, f"{name}: landmark {lname!r} Position", 3)
    return PhantomDefinition(patterns, landmarks, desc)


def format_plus_matrix(m: np.ndarray) -> str:
    """``(4, 4)`` -> PLUS's Matrix attribute text: 16 row-major numbers, rows two spaces apart."""
    m = np.asarray(m, float).reshape(4, 4)
    return "  ".join(" ".join(f"{v:.9g}" for v in row) for row in m)


def transform_element(
    matrix_mm: np.ndarray,
    frm: str = "Image",
    to: str = "Probe",
    error: float | None = None,
    date: str | None = None,
) -> ET.Element:
    """A PLUS ``<Transform From= To= Matrix= Error= Date=>`` element.

    Parameters
    ----------
    matrix_mm : np.ndarray
        ``(4, 4)`` transform from ``frm`` to ``to`` (for Image -> Probe: pixels -> mm).
    error : float, optional
        PLUS's Error attribute (fCal writes the mean 3D reprojection error, mm).
    date : str, optional
        Defaults to now in PLUS's ``%m%d%y_%H%M%S`` format.
    """
    el = ET.Element("Transform")
    el.set("From", frm)
    el.set("To", to)
    el.set("Matrix", format_plus_matrix(matrix_mm))
    if error is not None:
        el.set("Error", f"{error:.6g}")
    el.set("Date", date if date is not None else _dt.datetime.now().strftime("%m%d%y_%H%M%S"))
    return el


def transform_element_text(
    matrix_mm: np.ndarray,
    frm: str = "Image",
    to: str = "Probe",
    error: float | None = None,
    date: str | None = None,
) -> str:
    """:func:`transform_element` serialised as one XML string."""
    return ET.tostring(transform_element(matrix_mm, frm, to, error, date), encoding="unicode")


def write_calibration(
    out: str | Path,
    matrix_mm: np.ndarray,
    error: float | None = None,
    base_config: str | Path | None = None,
    frm: str = "Image",
    to: str = "Probe",
) -> Path:
    """Write a PLUS configuration holding the calibration Transform.

    With ``base_config`` the whole file is copied and its ``frm -> to`` Transform replaced (or added to
    CoordinateDefinitions); without it a minimal ``<PlusConfiguration>`` with only that Transform is written.
    """
    if base_config is not None:
        try:
            tree = ET.parse(base_config)
        except (OSError, ET.ParseError) as e:
            raise UserError(f"{base_config}: cannot be read as PLUS configuration XML ({e})") from e
        root = tree.getroot()
    else:
        root = ET.Element("PlusConfiguration", {"version": "2.1"})
        tree = ET.ElementTree(root)
    cd = root.find("CoordinateDefinitions")
    if cd is None:
        cd = ET.SubElement(root, "CoordinateDefinitions")
    for t in list(cd.findall("Transform")):
        if (t.get("From"), t.get("To")) in ((frm, to), (to, frm)):
            cd.remove(t)
    cd.append(transform_element(matrix_mm, frm, to, error))
    ET.indent(tree, space="  ")
    p = Path(out)
    tree.write(p, encoding="utf-8", xml_declaration=False)
    return p
