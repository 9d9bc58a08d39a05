"""Fuzzing the PLUS sequence-file parser: random and mutated headers must give a sequence or a UserError.

:func:`fuzz_sequence_parser` builds small valid MetaImage and NRRD sequences, mutates them (lines dropped,
duplicated or shuffled, values replaced by odd tokens, numbers made huge or negative, data truncated or
corrupted, bytes flipped) and parses each with :func:`parse_sequence_bytes`, then touches every accessor
(timestamps, transforms, statuses). Any exception other than :class:`UserError` is a failure; so is a
UserError message that is not one line. ``mlrecon bench fuzz`` can call it with ``cases=10000``.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable

import numpy as np

from mlrecon.errors import UserError
from mlrecon.io.plus_sequence import PlusSequence, parse_sequence_bytes

ODD_TOKENS = [
    "",
    " ",
    "-1",
    "0",
    "1e400",
    "nan",
    "inf",
    "-0",
    "99999999999999999999999",
    "3.5",
    "True",
    "False",
    "LOCAL",
    "MET_UCHAR",
    "MET_FLOAT",
    "MET_WHAT",
    "1 2",
    "1 2 3 4 5",
    "\x00",
    "\xff\xfe",
    "=",
    ":=",
    "OK",
    "INVALID",
    "a" * 300,
]


def seed_documents(rng: np.random.Generator) -> list[bytes]:
    """A few small valid sequence files (MetaImage plain and zlib, NRRD raw), ``bytes`` each."""
    w, h, n = int(rng.integers(1, 6)), int(rng.integers(1, 6)), int(rng.integers(1, 4))
    pix = rng.integers(0, 255, (n, h, w), dtype=np.uint8).tobytes()
    frame_lines = []
    for i in range(n):
        frame_lines += [
            f"Seq_Frame{i:04d}_ProbeToTrackerTransform = 1 0 0 {i} 0 1 0 2 0 0 1 3 0 0 0 1",
            f"Seq_Frame{i:04d}_ProbeToTrackerTransformStatus = {'OK' if i % 2 == 0 else 'INVALID'}",
            f"Seq_Frame{i:04d}_Timestamp = {1.5 + i * 0.1:.3f}",
            f"Seq_Frame{i:04d}_ImageStatus = OK",
        ]
    base = [
        "ObjectType = Image",
        "NDims = 3",
        "BinaryData = True",
        "BinaryDataByteOrderMSB = False",
        f"DimSize = {w} {h} {n}",
        "ElementSpacing = 0.1 0.1 1",
        "ElementType = MET_UCHAR",
        "UltrasoundImageOrientation = MF",
    ]
    plain = "\n".join(base + ["CompressedData = False"] + frame_lines + ["ElementDataFile = LOCAL"]) + "\n"
    comp = zlib.compress(pix)
    zipped = (
        "\n".join(
            base
            + ["CompressedData = True", f"CompressedDataSize = {len(comp)}"]
            + frame_lines
            + ["ElementDataFile = LOCAL"]
        )
        + "\n"
    )
    nrrd = (
        "\n".join(
            [
                "NRRD0005",
                "type: unsigned char",
                "dimension: 3",
                f"sizes: {w} {h} {n}",
                "kinds: domain domain list",
                "encoding: raw",
                "endian: little",
            ]
            + [ln.replace(" = ", ":=") for ln in frame_lines]
        )
        + "\n\n"
    )
    return [plain.encode() + pix, zipped.encode("latin-1") + comp, nrrd.encode() + pix]


def mutate(doc: bytes, rng: np.random.Generator) -> bytes:
    """One to four random mutations of a document."""
    for _ in range(int(rng.integers(1, 5))):
        kind = int(rng.integers(0, 9))
        # Split header text from the binary payload at the data marker where there is one.
        marker = doc.find(b"ElementDataFile = LOCAL\n")
        if marker >= 0:
            cut = marker + len(b"ElementDataFile = LOCAL\n")
        else:
            nn = doc.find(b"\n\n")
            cut = nn + 2 if nn >= 0 else len(doc)
        head, data = doc[:cut], doc[cut:]
        lines = head.split(b"\n")
        if kind == 0 and len(lines) > 1:  # drop a line
            del lines[int(rng.integers(0, len(lines)))]
        elif kind == 1 and lines:  # duplicate a line
            i = int(rng.integers(0, len(lines)))
            lines.insert(i, lines[i])
        elif kind == 2 and lines:  # replace a value
            i = int(rng.integers(0, len(lines)))
            sep = b" = " if b" = " in lines[i] else (b":=" if b":=" in lines[i] else b": ")
            key = lines[i].split(sep, 1)[0]
            tok = ODD_TOKENS[int(rng.integers(0, len(ODD_TOKENS)))].encode("latin-1")
            lines[i] = key + sep + tok
        elif kind == 3:  # truncate the data
            data = data[: int(rng.integers(0, len(data) + 1))]
        elif kind == 4 and data:  # flip data bytes
            b = bytearray(data)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] ^= int(rng.integers(1, 256))
            data = bytes(b)
        elif kind == 5 and lines:  # numbers huge or negative
            i = int(rng.integers(0, len(lines)))
            lines[i] = lines[i].replace(b"1", b"-1" if rng.random() < 0.5 else b"4294967296")
        elif kind == 6:  # shuffle header lines
            order = rng.permutation(len(lines))
            lines = [lines[j] for j in order]
        elif kind == 7:  # random bytes anywhere
            b = bytearray(head)
            if b:
                b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
            lines = bytes(b).split(b"\n")
        else:  # append junk lines
            lines.insert(
                int(rng.integers(0, len(lines) + 1)), bytes(rng.integers(0, 256, 12, dtype=np.uint8))
            )
        doc = b"\n".join(lines) + data
    return doc


def random_document(rng: np.random.Generator) -> bytes:
    """Completely random bytes, sometimes with a plausible first line."""
    body = bytes(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8))
    prefix = [b"", b"NRRD0004\n", b"ObjectType = Image\n", b"ElementDataFile = LOCAL\n"][
        int(rng.integers(0, 4))
    ]
    return prefix + body


def exercise(seq: PlusSequence) -> None:
    """Touch every accessor that parses field text."""
    _ = seq.timestamps, seq.image_status, seq.spacing, seq.dimensions, seq.orientation
    for name in seq.transform_names():
        seq.transform(name)


def check_one(doc: bytes) -> str | None:
    """Parse one document; None if it behaved (sequence or one-line UserError), else what went wrong."""
    try:
        exercise(parse_sequence_bytes(doc, name="fuzz.mha"))
    except UserError as e:
        msg = str(e)
        if not msg or "\n" in msg:
            return f"UserError message is not one line: {msg[:80]!r}"
    except Exception as e:  # noqa: BLE001 - any other exception is the finding
        return f"{type(e).__name__}: {str(e)[:120]}"
    return None


def fuzz_sequence_parser(
    cases: int = 10_000, seed: int = 0, progress: Callable[[int, int], None] | None = None
) -> dict[str, object]:
    """Run ``cases`` fuzz cases; returns counts, rate and the first failures (with the offending bytes).

    Returns
    -------
    dict
        ``cases``, ``parsed`` (valid sequences), ``user_errors``, ``failures`` (count), ``examples`` (up to
        5 ``{"error", "document_hex"}``), ``seconds``, ``cases_per_s``.
    """
    rng = np.random.default_rng(seed)
    parsed = user_errors = 0
    failures: list[dict[str, str]] = []
    n_fail = 0
    t0 = time.perf_counter()
    for i in range(cases):
        if progress is not None and i % 500 == 0:
            progress(i, cases)
        r = rng.random()
        if r < 0.1:
            doc = random_document(rng)
        else:
            seeds = seed_documents(rng)
            doc = seeds[int(rng.integers(0, len(seeds)))]
            if r > 0.15:
                doc = mutate(doc, rng)
        err = check_one(doc)
        if err is None:
            try:
                parse_sequence_bytes(doc, name="fuzz.mha")
                parsed += 1
            except UserError:
                user_errors += 1
        else:
            n_fail += 1
            if len(failures) < 5:
                failures.append({"error": err, "document_hex": doc[:400].hex()})
    dt = time.perf_counter() - t0
    return {
        "cases": cases,
        "parsed": parsed,
        "user_errors": user_errors,
        "failures": n_fail,
        "examples": failures,
        "seconds": dt,
        "cases_per_s": cases / dt if dt > 0 else float("inf"),
    }
