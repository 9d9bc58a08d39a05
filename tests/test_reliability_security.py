"""Graph and config files are data, never code; weights load only through onnxruntime; relative paths in a
config resolve against the config's folder; sinks refuse paths outside the allowed folders.

The source scan (:func:`test_no_code_execution_primitives_in_the_package`) walks the AST of every module in
``mlrecon/`` and fails on a call that can run code or unpickle data, unless it is on the reviewed list below.
"""

from __future__ import annotations

import ast
import json
import os
import pickle
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mlrecon.cli import main
from mlrecon.errors import UserError
from mlrecon.io.mcap_io import Recorder, read
from mlrecon.runtime.messages import Pose, Scalar, Volume

PACKAGE = Path(__file__).resolve().parents[1] / "mlrecon"


class _Marker:
    """Unpickling this creates ``path``: proof that someone unpickled it."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        return (open, (str(self.path), "w"))


def write(folder: Path, text: str, name: str = "g.yaml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text(textwrap.dedent(text).lstrip("\n"))
    return p


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    """/x Scalars and /pose poses at 10 Hz, 5 messages each, and one small /v Volume."""
    p = tmp_path / "in.mcap"
    with Recorder(p) as r:
        for i in range(5):
            r.write("/x", i * 100_000_000, Scalar(float(i)))
            r.write("/pose", i * 100_000_000, Pose(np.eye(4)))
        r.write("/v", 0, Volume(np.ones((2, 3, 4), np.uint8), np.full(3, 1e-3), np.zeros(3)))
    return p


# --- YAML: graph files and calibration files ------------------------------------------------------------


def test_graph_python_tag_is_refused_with_line_and_column(
    tmp_path: Path, rec: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "PWNED"
    g = write(
        tmp_path,
        f"""
        stages:
          - name: p
            uses: util.passthrough
            inputs: {{in: /x}}
            params: !!python/object/apply:os.system ["touch {marker}"]
        """,
    )
    assert main(["validate", str(g)]) == 1
    out = capsys.readouterr().out
    assert f"{g}:5:13: YAML tag 'tag:yaml.org,2002:python/object/apply:os.system' is not allowed" in out
    assert main(["run", str(g), "--input", str(rec), "--no-output"]) == 2
    assert "nothing was run" in capsys.readouterr().err
    assert not marker.exists()


def test_set_value_is_data_too(tmp_path: Path, rec: Path, capsys: pytest.CaptureFixture[str]) -> None:
    marker = tmp_path / "PWNED"
    g = write(tmp_path, "stages:\n  - {name: f, uses: util.fault, inputs: {in: /x}, params: {every: 100}}\n")
    arg = f'f.every=!!python/object/apply:os.system ["touch {marker}"]'
    assert main(["run", str(g), "--input", str(rec), "--no-output", "--set", arg]) == 2
    err = capsys.readouterr().err
    assert "--set" in err and "not allowed" in err
    assert not marker.exists()


def _calibration_yaml(folder: Path, marker: Path) -> Path:
    p = folder / "evil.yaml"
    p.write_text(f'image_to_probe_mm: !!python/object/apply:os.system ["touch {marker}"]\n')
    return p


def test_calibration_yaml_python_tag_is_refused(tmp_path: Path) -> None:
    from mlrecon.calib.calibration_file import load_calibration

    marker = tmp_path / "PWNED"
    with pytest.raises(UserError, match="python/object/apply:os.system"):
        load_calibration(_calibration_yaml(tmp_path, marker))
    assert not marker.exists()


def test_calibration_yaml_error_is_one_line(tmp_path: Path) -> None:
    from mlrecon.calib.calibration_file import load_calibration

    with pytest.raises(UserError) as ei:
        load_calibration(_calibration_yaml(tmp_path, tmp_path / "PWNED"))
    assert "\n" not in str(ei.value) and "line 1" in str(ei.value)


# --- XML: PLUS configurations ---------------------------------------------------------------------------

LAUGHS = "".join(f' <!ENTITY l{i} "{("&l" + str(i - 1) + ";") * 10}">\n' for i in range(1, 10))
XML_BOMB = f"""<?xml version="1.0"?>
<!DOCTYPE PlusConfiguration [
 <!ENTITY l0 "lol">
{LAUGHS}]>
<PlusConfiguration><CoordinateDefinitions>
<Transform From="Image" To="Probe" Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1" Note="&l9;"/>
</CoordinateDefinitions><VolumeReconstruction OutputSpacing="1 1 1"/></PlusConfiguration>
"""
XXE_ATTR = """<?xml version="1.0"?>
<!DOCTYPE PlusConfiguration [ <!ENTITY xxe SYSTEM "file://{secret}"> ]>
<PlusConfiguration><CoordinateDefinitions>
<Transform From="Image" To="Probe" Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1" Error="&xxe;"/>
</CoordinateDefinitions><VolumeReconstruction OutputSpacing="1 1 1"/></PlusConfiguration>
"""
XXE_TEXT = """<?xml version="1.0"?>
<!DOCTYPE PlusConfiguration [ <!ENTITY xxe SYSTEM "file://{secret}"> ]>
<PlusConfiguration><Note>&xxe;</Note><CoordinateDefinitions>
<Transform From="Image" To="Probe" Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"/>
</CoordinateDefinitions><VolumeReconstruction OutputSpacing="1 1 1"/></PlusConfiguration>
"""


def _xml_readers() -> list[tuple[str, object]]:
    from mlrecon.calib.calibration_file import load_calibration
    from mlrecon.compound.plus_config import read_recon_config
    from mlrecon.io.plus_config import read_config
    from mlrecon.sim.nwire import load_phantom_definition

    return [
        ("io.plus_config.read_config", read_config),
        ("compound.plus_config.read_recon_config", read_recon_config),
        ("calib.calibration_file.load_calibration", load_calibration),
        ("sim.nwire.load_phantom_definition", load_phantom_definition),
    ]


@pytest.mark.parametrize("kind", ["bomb", "xxe-attribute", "xxe-text"])
def test_plus_xml_entities_do_not_expand(tmp_path: Path, kind: str) -> None:
    """Every XML reader of the project uses xml.etree on expat >= 2.4: entity bombs stop at expat's
    amplification limit and external entities are never fetched; each is one UserError sentence."""
    import time

    secret = tmp_path / "secret.txt"
    secret.write_text("SECRET-CONTENT-1234")
    text = {"bomb": XML_BOMB, "xxe-attribute": XXE_ATTR, "xxe-text": XXE_TEXT}[kind].format(secret=secret)
    p = tmp_path / "c.xml"
    p.write_text(text)
    for name, reader in _xml_readers():
        t0 = time.perf_counter()
        with pytest.raises(UserError) as ei:
            reader(p)  # type: ignore[operator]
        msg = str(ei.value)
        assert str(p) in msg and "\n" not in msg, (name, msg)
        assert "SECRET" not in msg, name
        assert time.perf_counter() - t0 < 2.0, name
    words = {"bomb": "amplification", "xxe-attribute": "external entity", "xxe-text": "undefined entity"}
    assert words[kind] in msg


# --- weights: onnxruntime only --------------------------------------------------------------------------


def test_pickled_weights_are_never_unpickled(
    tmp_path: Path, rec: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    marker = tmp_path / "PWNED"
    model = tmp_path / "model.pt"
    model.write_bytes(pickle.dumps(_Marker(marker)))
    g = write(
        tmp_path,
        f"""
        stages:
          - name: refine
            uses: refine.pose_refiner
            inputs: {{pose: /pose}}
            outputs: {{pose: /pose/refined}}
            params: {{model: {model.name}}}
        """,
    )
    assert main(["run", str(g), "--input", str(rec), "--no-output"]) == 2
    err = capsys.readouterr().err
    assert f"cannot load {model} as a Pose Refiner model" in err
    assert not marker.exists()


#: Calls that can run code, start processes or unpickle, and the reviewed places allowed to make them.
BUILTINS = ("eval", "exec", "compile", "__import__")  # as bare names (``re.compile`` is fine)
PREFIXES = (
    "os.system",
    "os.popen",
    "os.exec",
    "os.spawn",
    "subprocess.",
    "pickle.",
    "marshal.",
    "shelve.",
    "torch.load",
    "torch.jit.load",
    "yaml.load",
    "yaml.unsafe_load",
    "yaml.full_load",
    "importlib.import_module",
)
SUFFIXES = ("spec_from_file_location", "exec_module")
REVIEWED = {
    # the stage registry imports the package's own mlrecon/stages/* modules (names from pkgutil)
    ("runtime/stage.py", "importlib.import_module"),
    # the CLI dispatcher imports mlrecon.cli.<module> from its fixed command table
    ("cli/__init__.py", "importlib.import_module"),
    # `mlrecon bench NAME` runs bench/NAME.py from the repository, NAME checked against that folder
    ("cli/bench.py", "spec_from_file_location"),
    ("cli/bench.py", "exec_module"),
}


def _dotted(node: ast.expr) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _hits(tree: ast.AST) -> list[tuple[int, str]]:
    out: list[tuple[int, str]] = []
    imported: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                imported[a.asname or a.name] = a.name
                if a.name.split(".")[0] in ("subprocess", "pickle", "marshal", "shelve"):
                    out.append((node.lineno, a.name))
        elif isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                imported[a.asname or a.name] = f"{node.module}.{a.name}"
            if node.module.split(".")[0] in ("subprocess", "pickle", "marshal", "shelve"):
                out.append((node.lineno, node.module))
        elif isinstance(node, ast.Call):
            name = _dotted(node.func)
            head, _, rest = name.partition(".")
            full = imported.get(head, head) + (f".{rest}" if rest else "")
            hit = (
                (isinstance(node.func, ast.Name) and name in BUILTINS and name not in imported)
                or next((f for f in PREFIXES if full.startswith(f)), None)
                or next((f for f in SUFFIXES if full.split(".")[-1] == f), None)
            )
            if hit:
                out.append((node.lineno, name if hit is True else str(hit)))
            if any(k.arg == "shell" for k in node.keywords):
                out.append((node.lineno, "shell="))
            if full.endswith("np.load") or full.endswith("numpy.load"):
                safe = any(
                    k.arg == "allow_pickle" and isinstance(k.value, ast.Constant) and k.value.value is False
                    for k in node.keywords
                )
                if not safe:
                    out.append((node.lineno, "np.load without allow_pickle=False"))
    return out


def test_no_code_execution_primitives_in_the_package() -> None:
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for line, what in _hits(ast.parse(path.read_text(), str(path))):
            if (rel, what) not in REVIEWED:
                found.append(f"mlrecon/{rel}:{line}: {what}")
    assert not found, "\n".join(found)


def test_the_scan_finds_what_it_looks_for() -> None:
    bad = textwrap.dedent(
        """
        import pickle, subprocess, yaml, torch, numpy as np
        from os import system
        pickle.loads(b"")
        subprocess.run("ls", shell=True)
        yaml.load("a", Loader=yaml.Loader)
        torch.load("w.pt")
        np.load("x.npy")
        np.load("y.npy", allow_pickle=False)
        system("ls")
        eval("1")
        """
    )
    whats = [w for _l, w in _hits(ast.parse(bad))]
    for w in ("pickle", "pickle.", "subprocess", "subprocess.", "shell=", "yaml.load", "torch.load"):
        assert w in whats, (w, whats)
    assert "os.system" in whats and "eval" in whats, whats
    assert not _hits(ast.parse("import re\nre.compile('x')\nmodel.eval()\nyaml.safe_load('a')\n"))
    assert whats.count("np.load without allow_pickle=False") == 1


# --- paths ----------------------------------------------------------------------------------------------


def test_relative_paths_resolve_against_the_graph_folder(
    tmp_path: Path, rec: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    conf = tmp_path / "conf"
    conf.mkdir()
    mm = np.diag([0.1, 0.1, 1.0, 1.0]).tolist()
    (conf / "calib.yaml").write_text(json.dumps({"image_to_probe_mm": mm, "lag_s": 0.02}))
    g = write(
        conf,
        """
        stages:
          - name: calib
            uses: calibrate.static
            inputs: {trigger: /x}
            outputs: {calibration: /calibration/image_to_probe}
            params: {file: calib.yaml}
          - name: save
            uses: sink.mcap
            inputs: {c: /calibration/image_to_probe}
            params: {path: out/saved.mcap}
        """,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "calib.yaml").write_text(json.dumps({"image_to_probe_mm": np.eye(4).tolist()}))
    monkeypatch.chdir(elsewhere)  # a calib.yaml here too: the graph's folder must win
    out = tmp_path / "o.mcap"
    assert main(["run", str(g), "--input", str(rec), "--output", str(out)]) == 0
    assert f"stage 'save' wrote {conf / 'out' / 'saved.mcap'}" in capsys.readouterr().out
    cals = [p for tp, _t, p in read(out) if tp == "/calibration/image_to_probe"]
    assert len(cals) == 1
    np.testing.assert_allclose(cals[0].image_to_probe, np.diag([1e-4, 1e-4, 1e-3, 1.0]), atol=1e-12)
    assert [tp for tp, _t, _p in read(conf / "out" / "saved.mcap")] == ["/calibration/image_to_probe"]
    assert not (elsewhere / "out").exists()


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "symlink"])
def test_sinks_refuse_paths_outside_allowed_folders(
    tmp_path: Path, rec: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    monkeypatch.chdir(tmp_path)
    outside = tmp_path.parent / f"{tmp_path.name}-outside"
    outside.mkdir()
    (tmp_path / "out").mkdir()
    if kind == "symlink":
        os.symlink(outside, tmp_path / "out" / "link")
        target = "out/link/x"
    else:
        target = str(outside / "x") if kind == "absolute" else "out/../../x"
    for stage in (
        f"{{name: s, uses: sink.mcap, inputs: {{a: /x}}, params: {{path: {target}.mcap}}}}",
        f"{{name: s, uses: sink.volume, inputs: {{volume: /v}}, params: {{path: {target}.nrrd}}}}",
    ):
        g = write(tmp_path, "stages:\n  - " + stage + "\n")
        assert main(["run", str(g), "--input", str(rec), "--no-output"]) == 2
        err = capsys.readouterr().err
        assert "stage 's' may not write" in err and "outside the allowed folders" in err, err
    assert list(outside.iterdir()) == []
    # the same sinks write inside out/
    for stage in (
        "{name: s, uses: sink.mcap, inputs: {a: /x}, params: {path: out/ok.mcap}}",
        "{name: s, uses: sink.volume, inputs: {volume: /v}, params: {path: out/ok.nrrd}}",
    ):
        g = write(tmp_path, "stages:\n  - " + stage + "\n")
        assert main(["run", str(g), "--input", str(rec), "--no-output"]) == 0, capsys.readouterr().err
    assert {p.name for p in (tmp_path / "out").iterdir()} >= {"ok.mcap", "ok.nrrd"}
