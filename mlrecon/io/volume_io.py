"""Read and write scalar volumes as MetaImage (``.mha``/``.mhd``) and NRRD (``.nrrd``/``.nhdr``).

The in-memory :class:`~mlrecon.runtime.messages.Volume` is in SI metres; the files are in millimetres, as
3D Slicer, ITK and PLUS expect. Conversion happens here, once:

* ``Offset`` (MetaImage) / ``space origin`` (NRRD) = ``origin * 1000``: the centre of voxel (0, 0, 0), mm.
* ``ElementSpacing`` = ``spacing * 1000``; NRRD ``space directions`` column ``i`` = ``direction[:, i] *
  spacing[i] * 1000``.
* MetaImage ``TransformMatrix`` lists the direction cosines axis by axis (ITK's ``MetaImageIO`` writes
  ``direction[:, 0]`` then ``direction[:, 1]`` then ``direction[:, 2]``), i.e. ``direction.T.ravel()``.
* The coordinates are written as they are, tagged as LPS (``AnatomicalOrientation = RAI`` in MetaImage, which
  is ITK's name for LPS; ``space: left-posterior-superior`` in NRRD). That is what PLUS writes, so a volume of
  ours and a PLUS volume of the same data land on top of each other in Slicer (which converts LPS to RAS on
  load).
* Voxel order: ``data`` is (Z, Y, X) C-order, so x varies fastest, which is the file order of both formats.

A coverage (hit-count) volume, when given, is written beside the main file as ``<stem>.coverage<ext>`` on the
same grid (see :func:`coverage_path`).
"""

from __future__ import annotations

import gzip
import re
import zlib
from pathlib import Path

import numpy as np

from mlrecon.errors import UserError
from mlrecon.runtime.messages import Volume

_MET_OF_DTYPE: dict[str, str] = {
    "uint8": "MET_UCHAR",
    "int8": "MET_CHAR",
    "uint16": "MET_USHORT",
    "int16": "MET_SHORT",
    "uint32": "MET_UINT",
    "int32": "MET_INT",
    "float32": "MET_FLOAT",
    "float64": "MET_DOUBLE",
}
_DTYPE_OF_MET = {v: k for k, v in _MET_OF_DTYPE.items()}

_NRRD_OF_DTYPE: dict[str, str] = {
    "uint8": "uint8",
    "int8": "int8",
    "uint16": "uint16",
    "int16": "int16",
    "uint32": "uint32",
    "int32": "int32",
    "float32": "float",
    "float64": "double",
}
_NRRD_TYPE_ALIASES: dict[str, str] = {
    "uchar": "uint8",
    "unsigned char": "uint8",
    "uint8": "uint8",
    "uint8_t": "uint8",
    "signed char": "int8",
    "int8": "int8",
    "int8_t": "int8",
    "ushort": "uint16",
    "unsigned short": "uint16",
    "unsigned short int": "uint16",
    "uint16": "uint16",
    "uint16_t": "uint16",
    "short": "int16",
    "short int": "int16",
    "signed short": "int16",
    "int16": "int16",
    "int16_t": "int16",
    "uint": "uint32",
    "unsigned int": "uint32",
    "uint32": "uint32",
    "uint32_t": "uint32",
    "int": "int32",
    "signed int": "int32",
    "int32": "int32",
    "int32_t": "int32",
    "float": "float32",
    "double": "float64",
}

MM_PER_M = 1000.0


def coverage_path(path: str | Path) -> Path:
    """Where :func:`write_volume` puts the coverage volume of ``path``: ``<stem>.coverage<ext>``.

    ``out/vol.nrrd`` -> ``out/vol.coverage.nrrd``; ``out/vol.mha`` -> ``out/vol.coverage.mha``.
    """
    p = Path(path)
    return p.with_name(f"{p.stem}.coverage{p.suffix}")


def _check_volume(vol: Volume, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    data = np.asarray(vol.data)
    if data.ndim != 3:
        raise UserError(f"{what}: volume data must be 3-D (Z, Y, X), got shape {data.shape}")
    if data.dtype.name not in _MET_OF_DTYPE:
        raise UserError(f"{what}: volume dtype {data.dtype} is not one of {sorted(_MET_OF_DTYPE)}")
    spacing = np.asarray(vol.spacing, float).reshape(3)
    origin = np.asarray(vol.origin, float).reshape(3)
    direction = np.asarray(vol.direction, float).reshape(3, 3)
    if not np.all(spacing > 0) or not np.all(np.isfinite(spacing)):
        raise UserError(f"{what}: volume spacing must be positive and finite, got {spacing.tolist()} m")
    if not np.all(np.isfinite(origin)):
        raise UserError(f"{what}: volume origin must be finite, got {origin.tolist()} m")
    return data, spacing, origin, direction


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{float(v):.10g}" for v in np.ravel(values))


def write_volume(path: str | Path, vol: Volume, *, coverage: np.ndarray | None = None) -> Path:
    """Write ``vol`` to ``path`` as MetaImage (``.mha``) or NRRD (``.nrrd``), chosen by the suffix.

    Parameters
    ----------
    path : str or Path
        Output file, ``.mha`` or ``.nrrd`` (single file, data attached, little endian, uncompressed
        MetaImage / gzip NRRD).
    vol : Volume
        (Z, Y, X) data with spacing, origin (voxel (0,0,0) centre) and direction in metres.
    coverage : ndarray, optional
        (Z, Y, X) hit counts (any integer or float dtype) on the same grid, written to
        :func:`coverage_path` (``path``).

    Returns
    -------
    Path
        The main file written.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".mha", ".nrrd"):
        raise UserError(f"{p}: volume files must end in .mha or .nrrd, got {p.suffix or 'no suffix'!r}")
    data, spacing, origin, direction = _check_volume(vol, str(p))
    if coverage is not None:
        cov = np.asarray(coverage)
        if cov.shape != data.shape:
            raise UserError(f"{p}: coverage shape {cov.shape} differs from the volume's {data.shape}")
        if cov.dtype.name not in _MET_OF_DTYPE:
            cov = cov.astype(np.float32)
    p.parent.mkdir(parents=True, exist_ok=True)
    writer = _write_mha if suffix == ".mha" else _write_nrrd
    writer(p, data, spacing, origin, direction)
    if coverage is not None:
        writer(coverage_path(p), cov, spacing, origin, direction)
    return p


def _write_mha(
    p: Path, data: np.ndarray, spacing: np.ndarray, origin: np.ndarray, direction: np.ndarray
) -> None:
    nz, ny, nx = data.shape
    header = [
        "ObjectType = Image",
        "NDims = 3",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        "CompressedData = False",
        f"TransformMatrix = {_fmt(direction.T)}",
        f"Offset = {_fmt(origin * MM_PER_M)}",
        "CenterOfRotation = 0 0 0",
        "AnatomicalOrientation = RAI",
        f"ElementSpacing = {_fmt(spacing * MM_PER_M)}",
        f"DimSize = {nx} {ny} {nz}",
        "ElementNumberOfChannels = 1",
        f"ElementType = {_MET_OF_DTYPE[data.dtype.name]}",
        "ElementDataFile = LOCAL",
    ]
    body = np.ascontiguousarray(data, dtype=data.dtype.newbyteorder("<")).tobytes()
    with open(p, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(body)


def _write_nrrd(
    p: Path, data: np.ndarray, spacing: np.ndarray, origin: np.ndarray, direction: np.ndarray
) -> None:
    nz, ny, nx = data.shape
    cols = direction * (spacing * MM_PER_M)[None, :]
    dirs = " ".join("(" + ",".join(f"{float(v):.10g}" for v in cols[:, i]) + ")" for i in range(3))
    header = [
        "NRRD0004",
        "# Complete NRRD file format specification at: http://teem.sourceforge.net/nrrd/format.html",
        f"type: {_NRRD_OF_DTYPE[data.dtype.name]}",
        "dimension: 3",
        "space: left-posterior-superior",
        f"sizes: {nx} {ny} {nz}",
        f"space directions: {dirs}",
        "kinds: domain domain domain",
        "endian: little",
        "encoding: gzip",
        "space origin: (" + ",".join(f"{float(v):.10g}" for v in origin * MM_PER_M) + ")",
    ]
    body = np.ascontiguousarray(data, dtype=data.dtype.newbyteorder("<")).tobytes()
    with open(p, "wb") as f:
        f.write(("\n".join(header) + "\n\n").encode("ascii"))
        f.write(gzip.compress(body, compresslevel=1))


def read_volume(path: str | Path) -> Volume:
    """Read a MetaImage (``.mha``/``.mhd``) or NRRD (``.nrrd``/``.nhdr``) volume, converting mm to metres.

    Reads PLUS's reconstructed volumes and Slicer's saves: MetaImage with attached (``LOCAL``) or detached
    data, optionally zlib-compressed; NRRD ``raw`` or ``gzip`` encoding, attached or detached. 2-D images
    come back with Z = 1. Multi-component voxels are refused.

    Returns
    -------
    Volume
        data (Z, Y, X) in the file's dtype (native byte order), spacing / origin in metres, direction
        (3, 3) with the axes as columns.
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: volume file not found")
    suffix = p.suffix.lower()
    if suffix in (".mha", ".mhd"):
        return _read_mha(p)
    if suffix in (".nrrd", ".nhdr"):
        return _read_nrrd(p)
    raise UserError(f"{p}: unknown volume format {p.suffix!r}; expected .mha, .mhd, .nrrd or .nhdr")


def _split_header(raw: bytes, p: Path, terminator: re.Pattern[bytes]) -> tuple[str, int]:
    m = terminator.search(raw[: 1 << 20])
    if m is None:
        raise UserError(f"{p}: header end not found in the first MiB; not a volume file")
    return raw[: m.end()].decode("latin-1"), m.end()


def _read_mha(p: Path) -> Volume:
    raw = p.read_bytes()
    # The header ends at the line "ElementDataFile = ..." (always last in MetaImage).
    header_text, end = _split_header(raw, p, re.compile(rb"ElementDataFile\s*=\s*[^\r\n]*\r?\n"))
    fields: dict[str, str] = {}
    for line in header_text.splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            fields[k.strip()] = v.strip()
    try:
        ndims = int(fields.get("NDims", "3"))
        dims = [int(x) for x in fields["DimSize"].split()]
        etype = fields["ElementType"]
    except (KeyError, ValueError) as e:
        raise UserError(f"{p}: MetaImage header lacks a valid DimSize / ElementType ({e})") from None
    if etype not in _DTYPE_OF_MET:
        raise UserError(f"{p}: ElementType {etype} is not one of {sorted(_DTYPE_OF_MET)}")
    if int(fields.get("ElementNumberOfChannels", "1")) != 1:
        raise UserError(f"{p}: ElementNumberOfChannels must be 1 for a scalar volume")
    if ndims not in (2, 3) or len(dims) != ndims:
        raise UserError(f"{p}: NDims {ndims} with DimSize {dims}; expected a 2-D or 3-D image")
    spacing = _floats(
        fields.get("ElementSpacing", fields.get("ElementSize", "1 " * ndims)), ndims, p, "spacing"
    )
    origin = _floats(
        fields.get("Offset", fields.get("Origin", fields.get("Position", "0 " * ndims))), ndims, p, "Offset"
    )
    tm = _floats(
        fields.get("TransformMatrix", fields.get("Orientation", fields.get("Rotation", "")))
        or " ".join(str(v) for v in np.eye(ndims).ravel()),
        ndims * ndims,
        p,
        "TransformMatrix",
    )
    direction_nd = tm.reshape(ndims, ndims).T
    dtype = np.dtype(_DTYPE_OF_MET[etype])
    dtype = dtype.newbyteorder(
        ">"
        if fields.get("BinaryDataByteOrderMSB", fields.get("ElementByteOrderMSB", "False")).lower() == "true"
        else "<"
    )
    datafile = fields.get("ElementDataFile", "LOCAL")
    body = raw[end:] if datafile == "LOCAL" else (p.parent / datafile).read_bytes()
    if fields.get("CompressedData", "False").lower() == "true":
        try:
            body = zlib.decompress(body)
        except zlib.error as e:
            raise UserError(f"{p}: CompressedData is True but the data do not inflate ({e})") from None
    count = int(np.prod(dims))
    if len(body) < count * dtype.itemsize:
        raise UserError(
            f"{p}: DimSize {dims} of {etype} needs {count * dtype.itemsize} bytes, has {len(body)}"
        )
    a = np.frombuffer(body, dtype=dtype, count=count).astype(dtype.newbyteorder("="))
    return _assemble(a, dims, spacing, origin, direction_nd, ndims)


def _floats(text: str, n: int, p: Path, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.replace(",", " ").split()], float)
    except ValueError:
        raise UserError(f"{p}: {what} {text!r} is not a list of numbers") from None
    if v.size != n:
        raise UserError(f"{p}: {what} has {v.size} values, expected {n}")
    return v


def _assemble(
    a: np.ndarray,
    dims: list[int],
    spacing: np.ndarray,
    origin: np.ndarray,
    direction_nd: np.ndarray,
    ndims: int,
) -> Volume:
    if ndims == 2:
        dims = [*dims, 1]
        spacing = np.append(spacing, 1.0)
        origin = np.append(origin, 0.0)
        d = np.eye(3)
        d[:2, :2] = direction_nd
        direction_nd = d
    data = a.reshape(dims[2], dims[1], dims[0])
    return Volume(
        data=data,
        spacing=spacing / MM_PER_M,
        origin=origin / MM_PER_M,
        direction=direction_nd,
    )


def _read_nrrd(p: Path) -> Volume:
    raw = p.read_bytes()
    if not raw.startswith(b"NRRD"):
        raise UserError(f"{p}: not a NRRD file (no NRRD magic)")
    if p.suffix.lower() == ".nhdr":
        header_text, end = raw.decode("latin-1"), len(raw)
    else:
        header_text, end = _split_header(raw, p, re.compile(rb"\r?\n\r?\n"))
    fields: dict[str, str] = {}
    for line in header_text.splitlines()[1:]:
        if line.startswith("#") or ":" not in line:
            continue
        k, v = line.split(":", 1)
        fields[k.strip().lower()] = v.lstrip("=").strip()
    try:
        ndims = int(fields["dimension"])
        dims = [int(x) for x in fields["sizes"].split()]
        dtype = np.dtype(_NRRD_TYPE_ALIASES[fields["type"].lower()])
    except KeyError as e:
        raise UserError(f"{p}: NRRD header lacks or has an unknown {e} field") from None
    if ndims not in (2, 3) or len(dims) != ndims:
        raise UserError(f"{p}: NRRD dimension {ndims} with sizes {dims}; expected a scalar 2-D or 3-D image")
    endian = fields.get("endian", "little")
    dtype = dtype.newbyteorder(">" if endian == "big" else "<")
    if "space directions" in fields:
        vecs = re.findall(r"\(([^)]*)\)", fields["space directions"])
        if len(vecs) != ndims:
            raise UserError(
                f"{p}: space directions must give {ndims} vectors (scalar volume), got {len(vecs)}"
            )
        cols = np.array([[float(x) for x in v.split(",")] for v in vecs], float).T  # columns = axes
        spacing = np.linalg.norm(cols, axis=0)
        direction_nd = cols / spacing[None, :]
    else:
        spacing = _floats(fields.get("spacings", "1 " * ndims), ndims, p, "spacings")
        direction_nd = np.eye(ndims)
    if "space origin" in fields:
        origin = np.array([float(x) for x in fields["space origin"].strip("()").split(",")], float)
    else:
        origin = np.zeros(ndims)
    if "data file" in fields or "datafile" in fields:
        body = (p.parent / fields.get("data file", fields.get("datafile", ""))).read_bytes()
    else:
        body = raw[end:]
    enc = fields.get("encoding", "raw").lower()
    if enc in ("gzip", "gz"):
        try:
            body = gzip.decompress(body)
        except (OSError, EOFError) as e:
            raise UserError(f"{p}: NRRD encoding gzip but the data do not inflate ({e})") from None
    elif enc != "raw":
        raise UserError(f"{p}: NRRD encoding {enc!r} is not supported; expected raw or gzip")
    count = int(np.prod(dims))
    if len(body) < count * dtype.itemsize:
        raise UserError(f"{p}: NRRD sizes {dims} need {count * dtype.itemsize} bytes, has {len(body)}")
    a = np.frombuffer(body, dtype=dtype, count=count).astype(dtype.newbyteorder("="))
    return _assemble(a, dims, spacing, origin, direction_nd, ndims)
