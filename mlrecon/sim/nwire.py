"""N-wire calibration phantoms: PLUS PhantomDefinition parsing and wire labels in the B-mode plane.

The default geometry is fCal 2.0 (PerkLab, Queen's University; three N patterns of three wires), shipped with
the project in ``mlrecon/sim/data/fcal_2.0_phantom_definition.xml`` as a PLUS ``PhantomDefinition``; any PLUS
device-set XML that holds a ``PhantomDefinition`` (or that element alone) can be given instead.
Wire end points in the XML are in millimetres, converted to metres here.
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError

DEFAULT_DEFINITION = Path(__file__).with_name("data") / "fcal_2.0_phantom_definition.xml"


@dataclasses.dataclass(frozen=True)
class Wire:
    """One wire: its PLUS name and two end points (3,) in the phantom frame, metres."""

    name: str
    front: np.ndarray
    back: np.ndarray

    @property
    def direction(self) -> np.ndarray:
        d = self.back - self.front
        return d / np.linalg.norm(d)


@dataclasses.dataclass(frozen=True)
class NWirePhantom:
    """A multi-N phantom: ``patterns`` is a list of N patterns, each a list of three :class:`Wire`."""

    name: str
    patterns: list[list[Wire]]
    source: str

    @property
    def wires(self) -> list[Wire]:
        return [w for p in self.patterns for w in p]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners of the box holding every wire, metres."""
        pts = np.array([p for w in self.wires for p in (w.front, w.back)])
        return pts.min(0), pts.max(0)


def _floats3(text: str | None, where: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (text or "").split()], float)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,):
        raise UserError(f"{where} is {text!r}, expected three numbers in mm")
    return v * 1e-3


def load_phantom_definition(path: str | Path | None = None) -> NWirePhantom:
    """Read the N-wire patterns of a PLUS PhantomDefinition.

    Parameters
    ----------
    path : path, optional
        PLUS device-set XML or a bare ``PhantomDefinition`` file; default the shipped fCal 2.0 definition.

    Raises
    ------
    UserError
        The file is missing, not XML, or has no ``Pattern Type="NWire"`` with three wires.
    """
    p = Path(path) if path is not None else DEFAULT_DEFINITION
    if not p.is_file():
        raise UserError(f"{p}: no such phantom definition file")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise UserError(f"{p}: not valid XML ({e})") from None
    pd = root if root.tag == "PhantomDefinition" else root.find(".//PhantomDefinition")
    if pd is None:
        raise UserError(f"{p}: no PhantomDefinition element")
    desc = pd.find("Description")
    name = (desc.get("Name", "") + " " + desc.get("Version", "")).strip() if desc is not None else p.stem
    patterns: list[list[Wire]] = []
    for i, pat in enumerate(pd.iter("Pattern")):
        if pat.get("Type", "") != "NWire":
            continue
        wires = []
        for w in pat.findall("Wire"):
            where = f"{p}: Pattern {i + 1} Wire {w.get('Name', '?')}"
            wires.append(
                Wire(
                    w.get("Name", ""),
                    _floats3(w.get("EndPointFront"), where + " EndPointFront"),
                    _floats3(w.get("EndPointBack"), where + " EndPointBack"),
                )
            )
        if len(wires) != 3:
            raise UserError(f"{p}: NWire pattern {i + 1} has {len(wires)} wires, expected 3")
        patterns.append(wires)
    if not patterns:
        raise UserError(f'{p}: PhantomDefinition has no Pattern with Type="NWire"')
    return NWirePhantom(name or "N-wire", patterns, str(p))


def wire_distance(points: np.ndarray, wires: list[Wire]) -> np.ndarray:
    """Distance (...) metres from points (..., 3) to the nearest wire line, and the nearest wire's index.

    Returns
    -------
    ndarray
        (..., 2): distance, wire index (as float).
    """
    best = np.full(points.shape[:-1], np.inf)
    idx = np.full(points.shape[:-1], -1.0)
    for k, w in enumerate(wires):
        d = points - w.front
        along = d @ w.direction
        perp = d - along[..., None] * w.direction
        dist = np.linalg.norm(perp, axis=-1)
        closer = dist < best
        best = np.where(closer, dist, best)
        idx = np.where(closer, float(k), idx)
    return np.stack([best, idx], axis=-1)


def wire_intersections(T_Ph_I: np.ndarray, wires: list[Wire]) -> np.ndarray:
    """Where each wire crosses the image plane, as image pixels (n_wires, 2) (u, v); NaN where parallel.

    ``T_Ph_I`` maps (u, v, w, 1) pixels to phantom metres (an affine map whose third column is the plane
    normal direction); the plane is w = 0.
    """
    A = np.asarray(T_Ph_I, float)
    out = np.full((len(wires), 2), np.nan)
    Ainv = np.linalg.inv(A)
    for k, w in enumerate(wires):
        a = Ainv @ np.append(w.front, 1.0)
        b = Ainv @ np.append(w.back, 1.0)
        dw = b[2] - a[2]
        if abs(dw) < 1e-12:
            continue
        s = -a[2] / dw
        q = a + s * (b - a)
        out[k] = q[:2]
    return out
