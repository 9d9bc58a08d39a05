"""Every fuzz campaign of issue 8 (hypothesis), 10,000 cases each: zero unhandled exceptions expected.

``mlrecon bench fuzz [--quick] [--json] [-o cases=N] [-o only=NAME,...]`` (``--quick``: 500 cases;
``mlrecon bench fuzz_all`` is an alias). Campaigns:

* ``mcap_decoders`` (:func:`fuzz_decoders`): :func:`mlrecon.runtime.messages.decode` on bytes per schema,
  half random bytes, half a valid encoding with bytes flipped, cut or inserted. Allowed outcome: a payload
  or ``messages.DecodeError``.
* ``mcap_reader`` (:func:`fuzz_reader`): a small valid recording (several chunks, metadata, two channels,
  with or without summary) mutated (truncation, flipped bytes, overwritten spans, inserted/deleted spans),
  then opened, replayed decoded (non-strict) and inspected. Allowed outcome: messages (with warnings) or
  one ``UserError``.
* ``graph_loader``: :func:`mlrecon.runtime.graph_fuzz.fuzz_loader` (graph texts loaded, ``--set`` and
  validated against the built-in registry). Allowed outcome: a graph or located one-line problems.
* ``plus_sequence``: :func:`mlrecon.io.plus_fuzz.fuzz_sequence_parser` (random and mutated MetaImage /
  NRRD sequence files). Allowed outcome: a parsed sequence or one one-line ``UserError``.

Anything else, and in the MCAP campaigns any case slower than 5 s (a hang), counts as unhandled. The result
has, per campaign, ``cases``, ``unhandled``, ``seconds`` and the campaign's own counts; ``ok`` is true when
every campaign has zero unhandled. There is no baseline: the number that matters is the unhandled count.
The helpers :func:`fuzz_decoders`, :func:`fuzz_reader`, :func:`sample_payloads` and
:func:`sample_recording` are reused by ``tests/test_messages_fuzz.py``.
"""

from __future__ import annotations

import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from mlrecon.cli.inspect import summarize
from mlrecon.errors import UserError
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.io.mcap_recover import McapSource, RecordingWarning
from mlrecon.io.plus_fuzz import fuzz_sequence_parser
from mlrecon.runtime import messages as m
from mlrecon.runtime.graph_fuzz import fuzz_loader

SLOW_CASE_S = 5.0


def sample_payloads() -> list[Any]:
    """One valid payload of every schema."""
    T = np.eye(4)
    T[:3, 3] = (0.01, -0.02, 0.3)
    return [
        m.Image(np.arange(12, dtype=np.uint8).reshape(3, 4), "mono8", "image"),
        m.Image(np.ones((2, 3, 3), np.uint8), "rgb8", "camera"),
        m.Image(np.full((2, 2), 0.5, np.float32), "32FC1", "camera"),
        m.CameraInfo(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), 640, 480),
        m.Pose(T),
        m.Pose.missing(),
        m.Transform(T, "camera", "probe"),
        m.Calibration(np.diag([1e-4, 1e-4, 1.0, 1.0]), 0.02, 5e-4, "test"),
        m.DivergenceCheck(np.zeros(3), np.ones(3), 0.1, 0.05, True, True, "far"),
        m.Volume(np.zeros((2, 3, 4), np.uint8), np.full(3, 1e-3), np.zeros(3)),
        m.StageStats("track", 10, 9, 1, 0.001, 0.002, 0),
        m.Scalar(1.5, "x"),
        m.Text("hello"),
    ]


def sample_recording(path: Path, *, summary: bool = True, chunk_size: int = 600) -> int:
    """Write a small multi-chunk recording of every payload type; returns the message count."""
    rec = Recorder(path, chunk_size=chunk_size, flush_interval_s=None)
    rec.add_metadata("fuzz", {"seed": "0"})
    n = 0
    for i in range(6):
        for j, p in enumerate(sample_payloads()):
            rec.write(f"/ch{j}", i * 10_000_000 + j, p)
            n += 1
    rec.flush()
    partial = path.read_bytes()  # what a killed writer leaves: the chunks, no summary
    rec.close()
    if not summary:
        path.write_bytes(partial)
    return n


def _mutate(data: bytes, ops: list[tuple[int, int, int, bytes]]) -> bytes:
    """Apply (kind, position, length, bytes) edits: 0 truncate, 1 xor, 2 overwrite, 3 insert, 4 delete."""
    b = bytearray(data)
    for kind, pos, length, extra in ops:
        if not b:
            break
        pos %= len(b) + 1
        if kind == 0:
            del b[pos:]
        elif kind == 1:
            for k, x in enumerate(extra[: max(length, 1)]):
                if pos + k < len(b):
                    b[pos + k] ^= x or 0xFF
        elif kind == 2:
            b[pos : pos + len(extra)] = extra
        elif kind == 3:
            b[pos:pos] = extra
        else:
            del b[pos : pos + length]
    return bytes(b)


_SETTINGS = dict(
    deadline=None,
    database=None,
    derandomize=True,
    phases=[Phase.generate],
    suppress_health_check=list(HealthCheck),
)


def _run_given(strategy: st.SearchStrategy[Any], n: int, body: Callable[[Any], None]) -> None:
    @settings(max_examples=n, **_SETTINGS)  # type: ignore[arg-type]
    @given(strategy)
    def case(x: Any) -> None:
        body(x)

    case()


def fuzz_decoders(cases: int) -> dict[str, Any]:
    """Decode ``cases`` byte strings spread over every schema; returns counts and the first failures."""
    schemas = sorted(m.BY_SCHEMA)
    valid: dict[str, bytes] = {}
    for p in sample_payloads():
        name, data, _ = m.encode(p, 123)
        valid.setdefault(name, data)
    counts = {"cases": 0, "decoded": 0, "decode_error": 0, "unhandled": 0, "slow": 0}
    failures: list[str] = []
    edits = st.lists(
        st.tuples(
            st.integers(1, 4), st.integers(0, 1 << 16), st.integers(0, 16), st.binary(min_size=1, max_size=8)
        ),
        min_size=1,
        max_size=4,
    )
    strategy = st.tuples(st.sampled_from(schemas), st.booleans(), st.binary(max_size=256), edits)

    def body(x: tuple[str, bool, bytes, list[tuple[int, int, int, bytes]]]) -> None:
        schema, use_random, raw, ops = x
        data = raw if use_random else _mutate(valid[schema], ops)
        counts["cases"] += 1
        t0 = time.perf_counter()
        try:
            m.decode(schema, data)
            counts["decoded"] += 1
        except m.DecodeError:
            counts["decode_error"] += 1
        except Exception:
            counts["unhandled"] += 1
            if len(failures) < 5:
                failures.append(f"{schema} {data[:64]!r}: {traceback.format_exc(limit=2)}")
        if time.perf_counter() - t0 > SLOW_CASE_S:
            counts["slow"] += 1

    _run_given(strategy, cases, body)
    return {**counts, "failures": failures}


def fuzz_reader(cases: int, workdir: Path | None = None) -> dict[str, Any]:
    """Open, replay and inspect ``cases`` mutated recordings; returns outcome counts and first failures."""
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        base_dir = Path(tmp)
        originals = {}
        for summary in (True, False):
            p = base_dir / f"orig_{summary}.mcap"
            sample_recording(p, summary=summary)
            originals[summary] = p.read_bytes()
        target = base_dir / "case.mcap"
        counts = {
            "cases": 0,
            "read_ok": 0,
            "read_with_warnings": 0,
            "user_error": 0,
            "unhandled": 0,
            "slow": 0,
            "messages_recovered": 0,
        }
        failures: list[str] = []
        max_s = 0.0
        edits = st.lists(
            st.tuples(
                st.integers(0, 4),
                st.integers(0, 1 << 20),
                st.integers(0, 64),
                st.binary(min_size=1, max_size=32),
            ),
            min_size=1,
            max_size=3,
        )

        def body(x: tuple[bool, list[tuple[int, int, int, bytes]]]) -> None:
            nonlocal max_s
            summary, ops = x
            target.write_bytes(_mutate(originals[summary], ops))
            counts["cases"] += 1
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", RecordingWarning)
                    src = McapSource(target)
                    n = sum(1 for _ in read(src))
                    summarize(target)
                counts["messages_recovered"] += n
                counts["read_with_warnings" if caught else "read_ok"] += 1
            except UserError:
                counts["user_error"] += 1
            except Exception:
                counts["unhandled"] += 1
                if len(failures) < 5:
                    failures.append(f"{ops!r}: {traceback.format_exc(limit=3)}")
            dt = time.perf_counter() - t0
            max_s = max(max_s, dt)
            if dt > SLOW_CASE_S:
                counts["slow"] += 1

        _run_given(st.tuples(st.booleans(), edits), cases, body)
    return {**counts, "max_case_s": max_s, "failures": failures}


def _decoders(cases: int) -> dict[str, Any]:
    r = fuzz_decoders(cases)
    return {**r, "unhandled": r["unhandled"] + r["slow"]}


def _reader(cases: int) -> dict[str, Any]:
    r = fuzz_reader(cases)
    return {**r, "unhandled": r["unhandled"] + r["slow"]}


def _graph(cases: int) -> dict[str, Any]:
    return fuzz_loader(cases)


def _plus(cases: int) -> dict[str, Any]:
    r = dict(fuzz_sequence_parser(cases, seed=0))
    r["unhandled"] = r.pop("failures")
    r["failures"] = r.pop("examples")
    return r


CAMPAIGNS: dict[str, Callable[[int], dict[str, Any]]] = {
    "mcap_decoders": _decoders,
    "mcap_reader": _reader,
    "graph_loader": _graph,
    "plus_sequence": _plus,
}


def run(options: dict[str, Any]) -> dict[str, Any]:
    """Run the chosen campaigns (``-o only=a,b``; all by default), ``-o cases=N`` each.

    Returns
    -------
    dict
        ``ok``, ``cases_per_campaign``, ``unhandled_total`` and ``campaigns``: per campaign its counts,
        ``unhandled`` and ``seconds``.
    """
    cases = int(options.get("cases", 500 if options.get("quick") else 10_000))
    only = [c for c in str(options.get("only", "")).split(",") if c] or list(CAMPAIGNS)
    unknown = [c for c in only if c not in CAMPAIGNS]
    if unknown:
        raise UserError(f"-o only={','.join(unknown)}: unknown campaign; choose from {', '.join(CAMPAIGNS)}")
    results: dict[str, Any] = {}
    for name in only:
        t0 = time.perf_counter()
        r = CAMPAIGNS[name](cases)
        results[name] = {**r, "seconds": round(time.perf_counter() - t0, 2)}
    total = sum(int(r["unhandled"]) for r in results.values())
    return {
        "ok": total == 0,
        "cases_per_campaign": cases,
        "unhandled_total": total,
        "campaigns": results,
    }
