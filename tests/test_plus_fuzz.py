"""Property test of the PLUS sequence-header parser: any header gives a sequence or one-sentence UserError."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mlrecon.io.plus_fuzz import check_one, fuzz_sequence_parser, mutate, seed_documents

KEYS = [
    "NDims",
    "DimSize",
    "ElementType",
    "ElementSpacing",
    "CompressedData",
    "CompressedDataSize",
    "BinaryDataByteOrderMSB",
    "ElementNumberOfChannels",
    "ElementDataFile",
    "Seq_Frame0000_Timestamp",
    "Seq_Frame0001_ProbeToTrackerTransform",
    "Seq_Frame0000_ImageStatus",
    "UltrasoundImageOrientation",
]
VALUES = st.one_of(
    st.sampled_from(
        [
            "3",
            "2",
            "4",
            "1 1 1",
            "2 2 2",
            "0 0 5",
            "MET_UCHAR",
            "MET_FLOAT",
            "MET_SHORT",
            "True",
            "False",
            "LOCAL",
            "OK",
            "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
            "-5",
            "1e309",
            "nan",
        ]
    ),
    st.text(max_size=20),
    st.integers(-10, 10**12).map(str),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lines=st.lists(st.tuples(st.sampled_from(KEYS), VALUES), max_size=12),
    data=st.binary(max_size=64),
    nrrd=st.booleans(),
)
def test_random_headers_never_crash(lines: list[tuple[str, str]], data: bytes, nrrd: bool) -> None:
    if nrrd:
        head = "NRRD0004\n" + "".join(
            f"{k.lower()}: {v}\n" if i % 2 else f"{k}:={v}\n" for i, (k, v) in enumerate(lines)
        )
        doc = head.encode("utf-8", "replace") + b"\n" + data
    else:
        doc = "".join(f"{k} = {v}\n" for k, v in lines).encode("utf-8", "replace") + data
    assert check_one(doc) is None


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_mutated_valid_files_never_crash(seed: int) -> None:
    rng = np.random.default_rng(seed)
    docs = seed_documents(rng)
    assert all(check_one(d) is None for d in docs)  # the seeds themselves parse
    assert check_one(mutate(docs[int(rng.integers(0, 3))], rng)) is None


def test_fuzz_campaign_function() -> None:
    r = fuzz_sequence_parser(400, seed=7)
    assert r["failures"] == 0 and r["parsed"] > 0 and r["user_errors"] > 0  # type: ignore[operator]
