"""Calibration files: MLRecon's YAML and PLUS configuration XML.

YAML (written by ``mlrecon calibrate spatial --out X.yaml`` / ``calibrate temporal --out``)::

    format: mlrecon-calibration/1
    image_to_probe_mm: 4x4, pixels (u, v, 0, 1) -> probe millimetres (PLUS's ImageToProbe)
    image_to_probe_m: the same in metres (what /calibration/image_to_probe carries)
    error_mm: PLUS 3D reprojection error of the validation set
    us_lag_s: ultrasound stream lag behind the pose stream (MLRecon convention), seconds
    tracker_lag_s: the same as PLUS's TrackerLagSec (= -us_lag_s)

:func:`load_calibration` reads either that YAML or a PLUS XML (``<Transform From="Image" To="Probe">`` in
CoordinateDefinitions, ``TrackerLagSec`` of a ``TemporalCalibrationResults`` element) and returns a
:class:`mlrecon.runtime.messages.Calibration` in SI units.
"""

from __future__ import annotations

import datetime as _dt
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mlrecon.errors import UserError
from mlrecon.io.plus_config import parse_config, write_calibration
from mlrecon.runtime.messages import Calibration

FORMAT = "mlrecon-calibration/1"
MM_PER_M = 1000.0
MAX_FILE_BYTES = 64 << 20  # a calibration is a few kB; refuse anything this large unread


def mm_to_m(t_probe_image_mm: np.ndarray) -> np.ndarray:
    """Pixels->mm ImageToProbe -> pixels->m (first three rows scaled by 1/1000)."""
    t = np.array(t_probe_image_mm, float)
    t[:3] /= MM_PER_M
    return t


def m_to_mm(t_probe_image_m: np.ndarray) -> np.ndarray:
    """Pixels->m ImageToProbe -> pixels->mm."""
    t = np.array(t_probe_image_m, float)
    t[:3] *= MM_PER_M
    return t


def save_yaml(
    path: str | Path,
    image_to_probe_mm: np.ndarray | None = None,
    error_mm: float | None = None,
    us_lag_s: float | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write an MLRecon calibration YAML (any of the spatial and temporal parts)."""
    doc: dict[str, Any] = {"format": FORMAT, "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    if image_to_probe_mm is not None:
        t = np.asarray(image_to_probe_mm, float)
        doc["image_to_probe_mm"] = [[float(v) for v in row] for row in t]
        doc["image_to_probe_m"] = [[float(v) for v in row] for row in mm_to_m(t)]
    if error_mm is not None:
        doc["error_mm"] = float(error_mm)
    if us_lag_s is not None:
        doc["us_lag_s"] = float(us_lag_s)
        doc["tracker_lag_s"] = float(-us_lag_s)
    if extra:
        doc.update(extra)
    p = Path(path)
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def save(
    path: str | Path,
    image_to_probe_mm: np.ndarray,
    error_mm: float | None = None,
    base_config: str | Path | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a spatial calibration as YAML (``.yaml``/``.yml``) or as PLUS XML (``.xml``)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return save_yaml(p, image_to_probe_mm, error_mm, extra=extra)
    if suffix == ".xml":
        return write_calibration(p, image_to_probe_mm, error_mm, base_config)
    raise UserError(f"--out {p}: expected a .yaml, .yml or .xml file name")


def _matrix(doc: dict[str, Any], key: str, name: str) -> np.ndarray:
    try:
        t = np.array(doc[key], float)
    except (TypeError, ValueError) as e:
        raise UserError(f"{name}: {key} is not a 4x4 matrix of numbers") from e
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise UserError(f"{name}: {key} is not a 4x4 matrix of finite numbers")
    return t


def load_calibration(path: str | Path, image_frame: str = "Image", probe_frame: str = "Probe") -> Calibration:
    """Read a calibration file (MLRecon YAML or PLUS XML) as a SI :class:`Calibration`.

    Raises
    ------
    UserError
        Missing file, unknown format, or no ImageToProbe in it.
    """
    p = Path(path)
    if p.exists() and not p.is_file() and not p.is_dir():
        raise UserError(f"{p} is not a regular file, expected a calibration file (PLUS XML or YAML)")
    if p.is_file() and p.stat().st_size > MAX_FILE_BYTES:
        raise UserError(f"{p} is larger than {MAX_FILE_BYTES >> 20} MiB, expected a calibration file")
    try:
        raw = p.read_bytes()
    except (FileNotFoundError, IsADirectoryError) as e:
        raise UserError(f"{p}: no such calibration file") from e
    except OSError as e:
        raise UserError(f"{p} cannot be read as a calibration file ({e.strerror})") from e
    text = raw.lstrip()
    if text.startswith(b"<"):
        cfg = parse_config(raw, name=str(p), path=p)
        t_mm = cfg.transform(image_frame, probe_frame)
        attrs = cfg.transform_attributes.get((image_frame, probe_frame), {})
        err = float(attrs["Error"]) if _is_number(attrs.get("Error")) else float("nan")
        lag = 0.0
        el = (
            cfg.root
            if cfg.root.tag == "TemporalCalibrationResults"
            else cfg.root.find(".//TemporalCalibrationResults")
        )
        if el is not None and _is_number(el.get("TrackerLagSec")):
            lag = -float(el.get("TrackerLagSec", "0"))
        return Calibration(mm_to_m(t_mm), lag, err / MM_PER_M, f"{p} (PLUS {image_frame}To{probe_frame})")
    try:
        doc = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise UserError(yaml_error_sentence(e, str(p))) from e
    if not isinstance(doc, dict):
        raise UserError(f"{p}: expected a YAML mapping with image_to_probe_mm")
    if "image_to_probe_m" in doc:
        t_m = _matrix(doc, "image_to_probe_m", str(p))
    elif "image_to_probe_mm" in doc:
        t_m = mm_to_m(_matrix(doc, "image_to_probe_mm", str(p)))
    else:
        raise UserError(f"{p} has no image_to_probe_mm (nor image_to_probe_m)")
    lag = (
        _number(doc, "us_lag_s", str(p))
        if "us_lag_s" in doc
        else -_number(doc, "tracker_lag_s", str(p), default=0.0)
    )
    err = _number(doc, "error_mm", str(p), default=float("nan")) / MM_PER_M
    return Calibration(t_m, lag, err, str(p))


_TAG_RE = re.compile(r"constructor for the tag '([^']*)'")


def yaml_error_sentence(error: yaml.YAMLError, name: str) -> str:
    """One line for a PyYAML error: ``name:line:column: what was wrong``, without PyYAML's caret drawing.

    Parameters
    ----------
    error : yaml.YAMLError
        What ``yaml.safe_load`` raised; its ``problem_mark`` (0-based line and column) gives the position.
    name : str
        The file, as the user named it.

    Returns
    -------
    str
        ``"F:L:C: YAML tag 'T' at line L, column C is not allowed, expected plain data ..."`` for a
        tag ``safe_load`` refuses (``!!python/...``), else
        ``"F:L:C: not valid YAML at line L, column C (while ...: problem), expected ..."``; lines and
        columns count from 1. Never more than one line.
    """
    if isinstance(error, yaml.reader.ReaderError):
        return (
            f"{name}: byte {error.position}: not valid YAML text ({error.reason}), "
            "expected PLUS XML or an MLRecon calibration YAML"
        )
    mark = getattr(error, "problem_mark", None) or getattr(error, "context_mark", None)
    where, at = name, ""
    if mark is not None:
        where = f"{name}:{mark.line + 1}:{mark.column + 1}"
        at = f" at line {mark.line + 1}, column {mark.column + 1}"
    problem = str(getattr(error, "problem", None) or type(error).__name__)
    tag = _TAG_RE.search(problem)
    if tag is not None:
        return (
            f"{where}: YAML tag {tag.group(1)!r}{at} is not allowed, expected plain data "
            "(numbers, strings, lists and mappings) in a calibration file"
        )
    context = getattr(error, "context", None)
    what = f"{context}: {problem}" if context else problem
    what = " ".join(what.split())
    return f"{where}: not valid YAML{at} ({what}), expected PLUS XML or an MLRecon calibration YAML"


def _number(doc: dict[str, Any], key: str, name: str, default: float = 0.0) -> float:
    """``doc[key]`` as a float (``default`` if absent); anything else is one :class:`UserError` sentence."""
    v = doc.get(key, default)
    if isinstance(v, bool) or not (isinstance(v, (int, float)) or (isinstance(v, str) and _is_number(v))):
        raise UserError(f"{name}: {key} is {str(v)[:40]!r}, expected a number")
    return float(v)


def _is_number(v: object) -> bool:
    try:
        float(str(v))
    except ValueError:
        return False
    return v is not None


def temporal_result_element(tracker_lag_s: float, error: float | None = None) -> ET.Element:
    """PLUS's ``<TemporalCalibrationResults TrackerLagSec=...>`` element."""
    el = ET.Element("TemporalCalibrationResults")
    el.set("TrackerLagSec", f"{tracker_lag_s:.7g}")
    if error is not None:
        el.set("CalibrationError", f"{error:.6g}")
    return el
