"""Damaged input through the real command line (separate processes with timeouts): one clear sentence, or a
replay of what is readable with a counted warning; never a hang, a MemoryError or a traceback.

MCAP: truncated, corrupt chunk, unknown schema, wrong schema on a channel a stage reads, not MCAP, empty,
through ``mlrecon run --input`` and ``mlrecon inspect``. PLUS: a sequence with a missing transform or a bad
header through ``mlrecon import-plus`` and ``mlrecon compound``.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from mlrecon.io.mcap_io import Recorder, read
from mlrecon.io.plus_sequence import PlusSequence, write_sequence
from mlrecon.runtime.messages import Image, Pose, Scalar

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 60


MEMORY_LIMIT = 3 << 30  # address space of each command: a runaway read fails fast instead of eating RAM


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def mlrecon(
    *args: str | Path, cwd: Path | None = None, timeout: float = TIMEOUT_S
) -> subprocess.CompletedProcess[str]:
    """Run ``python -m mlrecon ARGS`` in its own process (3 GiB address space); fail on a hang, a traceback
    or a MemoryError."""
    r = subprocess.run(
        [sys.executable, "-m", "mlrecon", *map(str, args)],
        cwd=cwd or REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=_limit_memory,
    )
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr, r.stderr
    return r


def one_sentence(stderr: str) -> str:
    """The single ``mlrecon: ...`` error line of a failed command."""
    lines = [ln for ln in stderr.strip().splitlines() if ln.startswith("mlrecon: ") and "warning" not in ln]
    assert len(lines) == 1, stderr
    return lines[0]


def graph_problem(stderr: str, graph: Path, words: str) -> str:
    """The ``GRAPH:LINE:COLUMN: message`` line of a graph problem containing ``words``."""
    lines = [ln for ln in stderr.splitlines() if ln.startswith(f"{graph}:8:20: ") and words in ln]
    assert len(lines) == 1, stderr
    return lines[0]


PIPE = """
stages:
  - name: p
    uses: util.passthrough
    inputs: {in: /x}
    outputs: {out: /y}
  - name: refine
    uses: refine.median
    inputs: {pose: /pose}
    outputs: {pose: /pose/refined}
"""
N = 300


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A recording of N Scalars on /x and N poses on /pose in many small chunks, and the graph."""
    d = tmp_path_factory.mktemp("damaged")
    rec = d / "good.mcap"
    with Recorder(rec, chunk_size=4096, flush_interval_s=None) as r:
        for i in range(N):
            t = i * 10_000_000
            r.write("/x", t, Scalar(float(i)))
            T = np.eye(4)
            T[:3, 3] = (0.001 * i, 0.0, 0.3)
            r.write("/pose", t, Pose(T))
    g = d / "g.yaml"
    g.write_text(textwrap.dedent(PIPE).lstrip())
    return rec, g


def chunk_offsets(data: bytes) -> list[int]:
    """Byte offsets of the chunk records (opcode 0x06) found through the file's summary."""
    import io

    from mcap.reader import make_reader

    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None
    return [ci.chunk_start_offset for ci in summary.chunk_indexes]


def replayed(out: Path, topic: str) -> int:
    return sum(1 for tp, _t, _p in read(out) if tp == topic)


def test_truncated_recording_replays_and_inspects(good: tuple[Path, Path], tmp_path: Path) -> None:
    rec, g = good
    cut = tmp_path / "cut.mcap"
    data = rec.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "o.mcap"
    r = mlrecon("run", g, "--input", cut, "--output", out)
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("mlrecon: warning: ")]
    assert len(warnings) == 1 and "no readable summary" in warnings[0] and "recovered" in warnings[0]
    n = replayed(out, "/y")
    assert 0.3 * N < n < 0.6 * N  # about half the file's messages, every complete chunk
    assert replayed(out, "/pose/refined") == replayed(out, "/pose")
    r = mlrecon("inspect", cut, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["summary"] is False and info["channels"]["/x"]["count"] == n
    assert info["damage"]["tail_lost_bytes"] > 0


def test_corrupt_chunk_is_skipped_and_counted(good: tuple[Path, Path], tmp_path: Path) -> None:
    rec, g = good
    data = bytearray(rec.read_bytes())
    offsets = chunk_offsets(bytes(data))
    assert len(offsets) >= 6
    bad = offsets[len(offsets) // 2] + 80  # inside the compressed records of a middle chunk
    data[bad : bad + 32] = bytes(b ^ 0xA5 for b in data[bad : bad + 32])
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    r = mlrecon("inspect", broken, "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["damage"]["bad_chunks"] == 1 and info["damage"]["skipped_messages"] > 0
    lost = info["damage"]["skipped_messages"]
    assert info["channels"]["/x"]["count"] + info["channels"]["/pose"]["count"] == 2 * N - lost
    out = tmp_path / "o.mcap"
    r = mlrecon("run", g, "--input", broken, "--output", out)
    assert r.returncode == 0, r.stderr
    assert any(ln.startswith("mlrecon: warning: ") for ln in r.stderr.splitlines())
    assert replayed(out, "/y") == info["channels"]["/x"]["count"]


def _raw_recording(path: Path, schema_name: str, encoding: str, data: bytes) -> Path:
    """/pose written with a schema of our choosing (the bytes are whatever ``data`` is)."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema_name, encoding, b"")
        cid = w.register_channel("/pose", "protobuf" if encoding == "protobuf" else "cdr", sid)
        for i in range(10):
            w.add_message(cid, i * 10_000_000, data, i * 10_000_000)
        w.finish()
    return path


def test_unknown_schema_on_a_read_channel(good: tuple[Path, Path], tmp_path: Path) -> None:
    _rec, g = good
    ros = _raw_recording(
        tmp_path / "ros.mcap", "geometry_msgs/msg/PoseStamped", "ros2msg", b"\x00\x01\x00\x00"
    )
    r = mlrecon("run", g, "--input", ros, "--no-output")
    assert r.returncode == 2
    assert "problem(s) in the graph; nothing was run" in one_sentence(r.stderr)
    line = graph_problem(r.stderr, g, "input 'pose' of stage 'refine' reads /pose")
    assert "'geometry_msgs/msg/PoseStamped'" in line and "cannot decode" in line
    r = mlrecon("inspect", ros, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["channels"]["/pose"]["schema"].startswith("geometry")


def test_wrong_schema_on_a_read_channel(good: tuple[Path, Path], tmp_path: Path) -> None:
    _rec, g = good
    wrong = tmp_path / "wrong.mcap"
    with Recorder(wrong) as r:
        for i in range(5):
            r.write("/pose", i, Image(np.zeros((2, 2), np.uint8), "mono8"))
            r.write("/x", i, Scalar(1.0))
    res = mlrecon("run", g, "--input", wrong, "--no-output")
    assert res.returncode == 2
    assert "1 problem(s) in the graph; nothing was run" in one_sentence(res.stderr)
    line = graph_problem(res.stderr, g, "input 'pose' of stage 'refine' expects Pose")
    assert "but /pose carries Image (foxglove.RawImage) (in the input recording)" in line


def test_right_schema_name_but_undecodable_bytes(good: tuple[Path, Path], tmp_path: Path) -> None:
    """The schema name matches, the bytes are not a PoseInFrame: skipped with a counted warning."""
    _rec, g = good
    junk = tmp_path / "junk.mcap"
    with Recorder(junk) as rec:
        for i in range(10):
            rec.write("/x", i * 10_000_000, Scalar(float(i)))
            rec.write_encoded("/pose", i * 10_000_000, "foxglove.PoseInFrame", b"\xff\xff\xff\xff\x0f")
    out = tmp_path / "o.mcap"
    r = mlrecon("run", g, "--input", junk, "--output", out, "--json")
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("mlrecon: warning: ")]
    assert warnings and any("/pose" in w and "10" in w for w in warnings), r.stderr
    assert replayed(out, "/pose/refined") == 0


@pytest.mark.parametrize(("content", "words"), [(b"", "empty"), (b"PK\x03\x04 a zip file", "not an MCAP")])
def test_not_mcap_and_empty(good: tuple[Path, Path], tmp_path: Path, content: bytes, words: str) -> None:
    _rec, g = good
    f = tmp_path / "in.mcap"
    f.write_bytes(content)
    for args in (("run", g, "--input", f, "--no-output"), ("inspect", f)):
        r = mlrecon(*args)
        assert r.returncode == 2
        msg = one_sentence(r.stderr)
        assert str(f) in msg and words in msg


# --- PLUS sequences -------------------------------------------------------------------------------------

CONFIG = """<PlusConfiguration version="2.1">
  <CoordinateDefinitions>
    <Transform From="Image" To="Probe" Matrix="0.2 0 0 0  0 0.2 0 0  0 0 0.2 0  0 0 0 1" />
  </CoordinateDefinitions>
  <VolumeReconstruction OutputSpacing="0.5 0.5 0.5" ImageCoordinateFrame="Image"
    ReferenceCoordinateFrame="Tracker" Interpolation="NEAREST_NEIGHBOR" CompoundingMode="MEAN"
    FillHoles="OFF" />
</PlusConfiguration>
"""


def _sequence(tmp_path: Path, drop: set[int] = frozenset(), drop_all: bool = False) -> Path:  # type: ignore[assignment]
    """Six 8x10 frames swept 1 mm along z; ``drop`` frames lack their ProbeToTrackerTransform."""
    frames = []
    for i in range(6):
        m = np.eye(4)
        m[2, 3] = float(i)
        f = {"Timestamp": f"{1 + 0.05 * i:.3f}", "ImageStatus": "OK"}
        if not drop_all and i not in drop:
            f["ProbeToTrackerTransform"] = " ".join(str(x) for x in m.ravel())
            f["ProbeToTrackerTransformStatus"] = "OK"
        frames.append(f)
    imgs = np.full((6, 8, 10), 100, np.uint8)
    seq = PlusSequence(imgs, frames, {"ElementSpacing": "1 1 1", "UltrasoundImageOrientation": "MF"})
    return write_sequence(seq, tmp_path / "seq.igs.mha", compress=False)


def test_plus_missing_transform_in_some_frames(tmp_path: Path) -> None:
    seq = _sequence(tmp_path, drop={2, 4})
    out = tmp_path / "r.mcap"
    r = mlrecon("import-plus", seq, "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    poses = [p for tp, _t, p in read(out) if tp == "/tracker/probe_to_tracker"]
    assert len(poses) == 6 and [p.valid for p in poses] == [True, True, False, True, False, True]
    cfg = tmp_path / "c.xml"
    cfg.write_text(CONFIG)
    vol = tmp_path / "v.mha"
    r = mlrecon(
        "compound", "--input", seq, "--plus-config", cfg, "--out", vol, "--backend", "numpy", "--json"
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["frames_used"] == 4, res  # the two frames without a transform are skipped and counted
    assert vol.is_file()


def test_plus_transform_missing_everywhere(tmp_path: Path) -> None:
    seq = _sequence(tmp_path, drop_all=True)
    cfg = tmp_path / "c.xml"
    cfg.write_text(CONFIG)
    out = tmp_path / "r.mcap"
    r = mlrecon("import-plus", seq, "--out", out, "--json")
    assert r.returncode == 0, r.stderr  # an image-only sequence is valid: images, no pose channel
    assert json.loads(r.stdout)["frames"] == 6
    assert not any(tp.startswith("/tracker/") for tp, _t, _p in read(out))
    vol = tmp_path / "v.mha"
    r = mlrecon("compound", "--input", seq, "--plus-config", cfg, "--out", vol, "--backend", "numpy")
    assert r.returncode == 2 and not vol.exists()
    msg = one_sentence(r.stderr)
    assert "cannot chain ImageToTracker" in msg and "frames known: Image, Probe" in msg


@pytest.mark.parametrize(
    ("old", "new", "words"),
    [
        ("DimSize = 10 8 6", "DimSize = 10 eight 6", "DimSize"),
        ("ElementType = MET_UCHAR", "ElementType = MET_WHAT", "ElementType"),
        ("DimSize = 10 8 6", "DimSize = 100000 100000 100000", "more than 16 GiB"),
        ("NDims = 3", "NDims = -3", "NDims"),
    ],
)
def test_plus_bad_header(tmp_path: Path, old: str, new: str, words: str) -> None:
    seq = _sequence(tmp_path)
    data = seq.read_bytes()
    assert old.encode() in data, data[:400]
    seq.write_bytes(data.replace(old.encode(), new.encode()))
    cfg = tmp_path / "c.xml"
    cfg.write_text(CONFIG)
    for args in (
        ("import-plus", seq, "--out", tmp_path / "r.mcap"),
        ("compound", "--input", seq, "--plus-config", cfg, "--out", tmp_path / "v.mha", "--backend", "numpy"),
    ):
        r = mlrecon(*args)
        assert r.returncode == 2, (args, r.stderr)
        msg = one_sentence(r.stderr)
        assert str(seq) in msg and words in msg


# --- not regular files ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("validate", "/dev/zero"), "not a regular file"),
        (
            ("run", "/dev/zero", "--no-input", "--no-output"),
            "is not a regular file, expected a pipeline file",
        ),
        (("run", "GRAPH", "--input", "/dev/zero", "--no-output"), "is not a regular file, expected an MCAP"),
        (("run", "GRAPH", "--input", "DIR", "--no-output"), "is not a regular file, expected an MCAP"),
        (("inspect", "/dev/zero"), "/dev/zero"),
        (("compound", "--input", "/dev/zero", "--out", "OUT/v.mha"), "/dev/zero"),
        (("import-plus", "DIR", "--out", "OUT/r.mcap"), "is a directory"),
    ],
)
def test_devices_and_folders_as_input(
    good: tuple[Path, Path], tmp_path: Path, args: tuple[str, ...], words: str
) -> None:
    _rec, g = good
    subs = {"GRAPH": str(g), "DIR": str(tmp_path), "OUT/v.mha": str(tmp_path / "v.mha")}
    subs["OUT/r.mcap"] = str(tmp_path / "r.mcap")
    r = mlrecon(*(subs.get(a, a) for a in args), timeout=20)
    assert r.returncode in (1, 2), r
    assert words in r.stderr + r.stdout, r.stderr


@pytest.mark.parametrize("where", ["sequence", "ElementDataFile"])
def test_import_plus_of_a_device_does_not_hang(tmp_path: Path, where: str) -> None:
    seq = Path("/dev/zero")
    if where == "ElementDataFile":
        seq = tmp_path / "h.mhd"
        seq.write_text(
            "ObjectType = Image\nNDims = 3\nDimSize = 4 3 2\nElementType = MET_UCHAR\n"
            "Seq_Frame0000_Timestamp = 1\nSeq_Frame0001_Timestamp = 2\nElementDataFile = /dev/zero\n"
        )
    r = mlrecon("import-plus", seq, "--out", tmp_path / "r.mcap", timeout=15)
    assert r.returncode == 2 and "/dev/zero" in r.stderr
