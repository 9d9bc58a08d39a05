"""Loading a pipeline graph file: safe YAML with a line and column for every node.

A graph file is data, never code: it is *composed* with :class:`yaml.SafeLoader` (so every node keeps its
start mark) and converted here node by node; only the standard YAML scalar tags are constructed, and any
other tag (``!!python/object``...) is reported as a problem at its line and column. This module checks the
*shape* of the file (top-level settings, the ``stages`` list and each stage's keys); the meaning (stage
types, params, ports, channel types, cycles) is checked by :mod:`mlrecon.runtime.validate`.

Positions are 1-based (line 1, column 1 is the first character), as editors show them.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import yaml

STAGE_KEYS = ("name", "uses", "inputs", "outputs", "params", "cadence", "policy", "queue", "on_error")
ON_ERROR = ("stop", "skip", "restart")
POLICIES = ("block", "drop-oldest", "latest")
STATS_CHANNEL = "/runtime/stats"
"""Channel the runtime itself writes (per-stage StageStats); a stage may not write it."""
MAX_GRAPH_BYTES = 16 << 20
"""Largest graph file read (a bigger one is a problem, not a memory spike)."""
MAX_NODES = 50_000
"""Upper bound on converted YAML nodes (alias expansion bombs stop here with a problem)."""

_MAP_TAG = "tag:yaml.org,2002:map"
_SEQ_TAG = "tag:yaml.org,2002:seq"
_SAFE_SCALAR_TAGS = {
    f"tag:yaml.org,2002:{t}" for t in ("str", "int", "float", "bool", "null", "timestamp", "binary")
}

Path_ = tuple[Any, ...]
_V = TypeVar("_V")


@dataclasses.dataclass(frozen=True)
class Loc:
    """Where something is: a file (or a ``--set`` argument) and a 1-based line and column (0 = unknown)."""

    file: str
    line: int = 0
    column: int = 0

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}" if self.line else self.file


@dataclasses.dataclass(frozen=True)
class Problem:
    """One problem of a graph file, with where it is."""

    loc: Loc
    message: str

    def __str__(self) -> str:
        return f"{self.loc}: {self.message}"

    def to_json(self) -> dict[str, Any]:
        return {
            "file": self.loc.file,
            "line": self.loc.line,
            "column": self.loc.column,
            "message": self.message,
        }


class GraphError(Exception):
    """A graph file with problems; ``problems`` lists every one of them."""

    def __init__(self, problems: list[Problem]) -> None:
        self.problems = list(problems)
        first = str(self.problems[0]) if self.problems else "invalid graph"
        more = f" (and {len(self.problems) - 1} more problems)" if len(self.problems) > 1 else ""
        super().__init__(first + more)


def closest(word: str, candidates: list[str] | tuple[str, ...], n: int = 3) -> str:
    """``"; did you mean a, b?"`` for the closest candidates of ``word``, or ``""``."""
    near = difflib.get_close_matches(word, list(candidates), n=n, cutoff=0.5)
    return f"; did you mean {', '.join(near)}?" if near else ""


# ---------------------------------------------------------------------------------------------------------
# YAML -> plain values with marks
# ---------------------------------------------------------------------------------------------------------


class Document:
    """A YAML document converted to plain values, with the position of every value and mapping key.

    Attributes
    ----------
    data : Any
        The document as dicts, lists and scalars.
    file : str
        File name used in positions.
    """

    def __init__(self, file: str) -> None:
        self.file = file
        self.data: Any = None
        self._marks: dict[Path_, Loc] = {}
        self._key_marks: dict[Path_, Loc] = {}

    def loc(self, path: Path_, key: bool = False) -> Loc:
        """Position of the value at ``path`` (or of its key, if ``key``); falls back to the nearest parent."""
        table = self._key_marks if key else self._marks
        p = tuple(path)
        while p:
            if p in table:
                return table[p]
            if key and p in self._marks:
                return self._marks[p]
            p = p[:-1]
        return self._marks.get((), Loc(self.file, 1, 1))

    def mark(self, path: Path_, loc: Loc) -> None:
        """Record that the value (and key) at ``path`` came from ``loc`` (a ``--set`` argument)."""
        self._marks[tuple(path)] = loc
        self._key_marks[tuple(path)] = loc

    def mark_missing(self, path: Path_, loc: Loc) -> None:
        """Like :meth:`mark` for ``path`` and its parents, but only where no position is known yet."""
        for i in range(1, len(path) + 1):
            self._marks.setdefault(tuple(path[:i]), loc)


def _loc(file: str, mark: Any) -> Loc:
    return Loc(file, mark.line + 1, mark.column + 1)


def _convert(doc: Document, node: yaml.Node, problems: list[Problem]) -> Any:
    constructor = yaml.constructor.SafeConstructor()
    count = 0

    def conv(n: yaml.Node, path: Path_, stack: tuple[int, ...]) -> Any:
        nonlocal count
        count += 1
        if count > MAX_NODES:
            raise _TooBig(_loc(doc.file, n.start_mark))
        if id(n) in stack:
            problems.append(Problem(_loc(doc.file, n.start_mark), "recursive YAML alias"))
            return None
        doc._marks[path] = _loc(doc.file, n.start_mark)
        if isinstance(n, yaml.MappingNode):
            if n.tag != _MAP_TAG:
                problems.append(Problem(_loc(doc.file, n.start_mark), f"YAML tag {n.tag!r} is not allowed"))
                return None
            out: dict[Any, Any] = {}
            for kn, vn in n.value:
                if kn.tag == "tag:yaml.org,2002:merge":
                    problems.append(
                        Problem(_loc(doc.file, kn.start_mark), "YAML merge keys (<<) are not supported")
                    )
                    continue
                if not isinstance(kn, yaml.ScalarNode):
                    problems.append(
                        Problem(_loc(doc.file, kn.start_mark), "a mapping key must be a plain scalar")
                    )
                    continue
                key = conv_scalar(kn)
                if not isinstance(key, (str, int, float, bool)) and key is not None:
                    problems.append(
                        Problem(_loc(doc.file, kn.start_mark), f"mapping key {key!r} is not a scalar")
                    )
                    continue
                if key in out:
                    problems.append(Problem(_loc(doc.file, kn.start_mark), f"duplicate key {key!r}"))
                    continue
                doc._key_marks[path + (key,)] = _loc(doc.file, kn.start_mark)
                out[key] = conv(vn, path + (key,), stack + (id(n),))
            return out
        if isinstance(n, yaml.SequenceNode):
            if n.tag != _SEQ_TAG:
                problems.append(Problem(_loc(doc.file, n.start_mark), f"YAML tag {n.tag!r} is not allowed"))
                return None
            return [conv(v, path + (i,), stack + (id(n),)) for i, v in enumerate(n.value)]
        assert isinstance(n, yaml.ScalarNode)
        return conv_scalar(n)

    def conv_scalar(n: yaml.Node) -> Any:
        if n.tag not in _SAFE_SCALAR_TAGS:
            problems.append(Problem(_loc(doc.file, n.start_mark), f"YAML tag {n.tag!r} is not allowed"))
            return None
        try:
            return constructor.construct_object(n, deep=True)
        except yaml.YAMLError as e:
            problems.append(Problem(_loc(doc.file, n.start_mark), f"bad YAML value: {_yaml_message(e)}"))
            return None
        except (ValueError, OverflowError) as e:
            problems.append(Problem(_loc(doc.file, n.start_mark), f"bad YAML value: {e}"))
            return None

    return conv(node, (), ())


class _TooBig(Exception):
    def __init__(self, loc: Loc) -> None:
        self.loc = loc


def _yaml_message(e: yaml.YAMLError) -> str:
    parts = [getattr(e, "context", None), getattr(e, "problem", None)]
    text = ", ".join(str(p) for p in parts if p)
    return text or str(e).splitlines()[0]


def parse_yaml(text: str, file: str) -> tuple[Document, list[Problem]]:
    """Compose ``text`` safely and convert it; syntax errors become problems with their position."""
    doc = Document(file)
    problems: list[Problem] = []
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        loc = _loc(file, mark) if mark is not None else Loc(file, 1, 1)
        problems.append(Problem(loc, f"YAML syntax error: {_yaml_message(e)}"))
        return doc, problems
    except yaml.YAMLError as e:
        problems.append(Problem(Loc(file, 1, 1), f"YAML error: {_yaml_message(e)}"))
        return doc, problems
    except (ValueError, RecursionError) as e:  # e.g. NUL characters, absurd nesting
        problems.append(Problem(Loc(file, 1, 1), f"unreadable YAML: {type(e).__name__}"))
        return doc, problems
    if node is None:
        doc.data = None
        return doc, problems
    try:
        doc.data = _convert(doc, node, problems)
    except _TooBig as e:
        problems.append(Problem(e.loc, f"document has more than {MAX_NODES} nodes (alias expansion?)"))
        doc.data = None
    except RecursionError:
        problems.append(Problem(Loc(file, 1, 1), "document is nested too deeply"))
        doc.data = None
    return doc, problems


# ---------------------------------------------------------------------------------------------------------
# The graph file's shape
# ---------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class StageSpec:
    """One entry of ``stages:`` as written (before the registry is consulted).

    ``index`` is the position in the file; ``path`` the document path of the entry, for positions.
    """

    index: int
    name: str
    uses: str
    inputs: dict[str, str]
    outputs: dict[str, str]
    params: dict[str, Any]
    cadence: dict[str, float]
    policy: dict[str, str]
    queue: dict[str, int]
    on_error: str
    path: Path_


@dataclasses.dataclass
class GraphSpec:
    """A graph file's content: shared settings and the stage list, with the document for positions.

    Attributes
    ----------
    file : str
        The graph file's name as given.
    base_dir : Path
        Folder of the graph file: relative paths in it resolve against this folder.
    settings : dict
        Top-level keys other than ``stages`` (``probe``, ``seed``, ``record``, and whatever stages share).
    stages : list of StageSpec
    doc : Document
    from_cli : set
    """

    file: str
    base_dir: Path
    settings: dict[str, Any]
    stages: list[StageSpec]
    doc: Document
    from_cli: set[Path_] = dataclasses.field(default_factory=set)
    """Document paths whose values came from ``--set`` (their relative paths resolve against the cwd)."""

    @property
    def seed(self) -> int:
        s = self.settings.get("seed", 0)
        return s if isinstance(s, int) and not isinstance(s, bool) else 0

    @property
    def record(self) -> list[str] | None:
        """Channels to record, or None for all."""
        r = self.settings.get("record", "all")
        return None if r == "all" or r is None else list(r)


def _mapping(doc: Document, path: Path_, value: Any, what: str, problems: list[Problem]) -> dict[Any, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        problems.append(Problem(doc.loc(path), f"{what} must be a mapping, got {type(value).__name__}"))
        return {}
    return value


def _per_port(
    doc: Document,
    path: Path_,
    raw: dict[Any, Any],
    key: str,
    problems: list[Problem],
    accept: Callable[[Any], bool],
    message: str,
    convert: Callable[[Any], _V],
) -> dict[str, _V]:
    """A stage's per-port setting ``key`` (a mapping port -> value), every value checked.

    Parameters
    ----------
    raw : dict
        The stage's entry in the graph file; ``path`` is its position.
    accept : callable
        True for a valid value.
    message : str
        The problem for a rejected value, a format string with ``{port!r}`` and ``{value!r}``.
    convert : callable
        Applied to each accepted value.

    Returns
    -------
    dict
        Accepted values by port name; each rejected one is a problem in ``problems`` instead.
    """
    out: dict[str, _V] = {}
    for port, value in _mapping(doc, path + (key,), raw.get(key), key, problems).items():
        if not accept(value):
            problems.append(Problem(doc.loc(path + (key, port)), message.format(port=port, value=value)))
        else:
            out[str(port)] = convert(value)
    return out


def _check_settings(doc: Document, settings: dict[Any, Any], problems: list[Problem]) -> None:
    for key in settings:
        if not isinstance(key, str):
            problems.append(Problem(doc.loc((key,), key=True), f"top-level key {key!r} must be a string"))
    if "seed" in settings:
        s = settings["seed"]
        if not isinstance(s, int) or isinstance(s, bool) or s < 0:
            problems.append(Problem(doc.loc(("seed",)), f"seed must be a non-negative integer, got {s!r}"))
    if "record" in settings:
        r = settings["record"]
        ok = r == "all" or (isinstance(r, list) and all(isinstance(c, str) and c.startswith("/") for c in r))
        if not ok:
            problems.append(Problem(doc.loc(("record",)), "record must be 'all' or a list of /channel names"))
    if "probe" in settings:
        p = settings["probe"]
        if not isinstance(p, dict):
            problems.append(Problem(doc.loc(("probe",)), "probe must be a mapping such as {mesh: FILE}"))
        elif "mesh" in p and not isinstance(p["mesh"], str):
            problems.append(
                Problem(doc.loc(("probe", "mesh")), f"probe.mesh must be a file path, got {p['mesh']!r}")
            )


def _stage_spec(doc: Document, i: int, raw: Any, problems: list[Problem]) -> StageSpec | None:
    path: Path_ = ("stages", i)
    if not isinstance(raw, dict):
        problems.append(Problem(doc.loc(path), f"stage entry must be a mapping, got {type(raw).__name__}"))
        return None
    for key in raw:
        if key not in STAGE_KEYS:
            problems.append(
                Problem(
                    doc.loc(path + (key,), key=True),
                    f"unknown stage key {key!r}{closest(str(key), STAGE_KEYS)}",
                )
            )
    name, uses = raw.get("name"), raw.get("uses")
    ok = True
    for key, val in (("name", name), ("uses", uses)):
        if key not in raw:
            problems.append(Problem(doc.loc(path), f"stage entry has no {key!r}"))
            ok = False
        elif not isinstance(val, str) or not val:
            problems.append(
                Problem(doc.loc(path + (key,)), f"stage {key} must be a non-empty string, got {val!r}")
            )
            ok = False
    if isinstance(name, str) and ("=" in name or name.strip() != name):
        problems.append(
            Problem(doc.loc(path + ("name",)), f"stage name {name!r} may not contain '=' or spaces")
        )

    def ports(key: str) -> dict[str, str]:
        m = _mapping(doc, path + (key,), raw.get(key), key, problems)
        out: dict[str, str] = {}
        for port, ch in m.items():
            if not isinstance(port, str):
                problems.append(
                    Problem(doc.loc(path + (key, port), key=True), f"port name {port!r} must be a string")
                )
            elif not isinstance(ch, str) or not ch.startswith("/") or len(ch) < 2 or " " in ch:
                problems.append(
                    Problem(
                        doc.loc(path + (key, port)),
                        f"{key[:-1]} {port!r} must name a channel like /camera/color, got {ch!r}",
                    )
                )
            else:
                out[port] = ch
        return out

    inputs, outputs = ports("inputs"), ports("outputs")
    params = _mapping(doc, path + ("params",), raw.get("params"), "params", problems)
    for k in list(params):
        if not isinstance(k, str):
            problems.append(
                Problem(doc.loc(path + ("params", k), key=True), f"param name {k!r} must be a string")
            )
            del params[k]
    cadence = _per_port(
        doc,
        path,
        raw,
        "cadence",
        problems,
        lambda hz: (
            not isinstance(hz, bool) and isinstance(hz, (int, float)) and hz > 0 and hz != float("inf")
        ),
        "cadence of {port!r} must be a positive rate in Hz, got {value!r}",
        float,
    )
    policy = _per_port(
        doc,
        path,
        raw,
        "policy",
        problems,
        lambda pol: pol in POLICIES,
        "policy of {port!r} must be one of " + ", ".join(POLICIES) + ", got {value!r}",
        str,
    )
    queue = _per_port(
        doc,
        path,
        raw,
        "queue",
        problems,
        lambda size: not isinstance(size, bool) and isinstance(size, int) and 1 <= size <= 100_000,
        "queue size of {port!r} must be an integer from 1 to 100000, got {value!r}",
        int,
    )
    on_error = raw.get("on_error", "stop")
    if on_error not in ON_ERROR:
        problems.append(
            Problem(
                doc.loc(path + ("on_error",)),
                f"on_error must be one of {', '.join(ON_ERROR)}, got {on_error!r}",
            )
        )
        on_error = "stop"
    if not ok:
        return None
    return StageSpec(
        i, str(name), str(uses), inputs, outputs, dict(params), cadence, policy, queue, on_error, path
    )


def spec_from_document(doc: Document, base_dir: Path) -> tuple[GraphSpec | None, list[Problem]]:
    """Check the shape of a converted document and build its :class:`GraphSpec`."""
    problems: list[Problem] = []
    data = doc.data
    if data is None:
        return None, [
            Problem(Loc(doc.file, 1, 1), "graph file is empty; expected a mapping with a 'stages' list")
        ]
    if not isinstance(data, dict):
        return None, [
            Problem(
                doc.loc(()), f"graph file must be a mapping with a 'stages' list, got {type(data).__name__}"
            )
        ]
    settings = {k: v for k, v in data.items() if k != "stages"}
    _check_settings(doc, settings, problems)
    raw_stages = data.get("stages")
    stages: list[StageSpec] = []
    if "stages" not in data:
        problems.append(Problem(doc.loc(()), "graph file has no 'stages' list"))
    elif not isinstance(raw_stages, list):
        problems.append(Problem(doc.loc(("stages",)), "'stages' must be a list of stage entries"))
    else:
        for i, raw in enumerate(raw_stages):
            s = _stage_spec(doc, i, raw, problems)
            if s is not None:
                stages.append(s)
    return GraphSpec(doc.file, base_dir, settings, stages, doc), problems


def load_spec(path: str | Path) -> tuple[GraphSpec | None, list[Problem]]:
    """Read a graph file and check its shape.

    Returns
    -------
    spec : GraphSpec or None
        None when the file is not a usable mapping at all.
    problems : list of Problem
    """
    p = Path(path)
    try:
        if p.exists() and not p.is_file() and not p.is_dir():
            return None, [
                Problem(Loc(str(path)), "not a regular file (a device or a pipe?); expected a graph file")
            ]
        with open(p, "rb") as f:
            raw = f.read(MAX_GRAPH_BYTES + 1)
    except OSError as e:
        return None, [Problem(Loc(str(path)), f"cannot read graph file: {e.strerror or e}")]
    if len(raw) > MAX_GRAPH_BYTES:
        return None, [Problem(Loc(str(path)), f"graph file is larger than {MAX_GRAPH_BYTES >> 20} MiB")]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        return None, [Problem(Loc(str(path), 1, 1), f"graph file is not UTF-8 text (byte {e.start})")]
    return load_text(text, str(path), p.resolve().parent)


def load_text(
    text: str, file: str = "<graph>", base_dir: Path | None = None
) -> tuple[GraphSpec | None, list[Problem]]:
    """Like :func:`load_spec` for text in memory (``base_dir`` defaults to the working directory)."""
    doc, problems = parse_yaml(text, file)
    if problems and doc.data is None:
        return None, problems
    spec, more = spec_from_document(doc, base_dir or Path.cwd())
    return spec, problems + more
