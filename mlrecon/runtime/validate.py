"""Validating a pipeline graph against the stage registry: every problem, each with file, line and column.

:func:`check` turns a graph file (plus ``--set`` overrides and, optionally, the input recording's
channel -> schema map) into a resolved :class:`Graph` or a list of :class:`~mlrecon.runtime.graph.Problem`.
It reports all problems it finds, not only the first: unknown stage types (with the closest names), unknown,
missing, ill-typed or out-of-range params, unknown ports, a port fed by a channel of another message type, an
input that nothing writes and the recording lacks, two writers of one channel, duplicate stage names and
cycles (edges into ``InputPort(feedback=True)`` ports do not count).
"""

from __future__ import annotations

import dataclasses
import heapq
from pathlib import Path
from typing import Any

from mlrecon.runtime import messages
from mlrecon.runtime.graph import (
    STATS_CHANNEL,
    GraphError,
    GraphSpec,
    Loc,
    Path_,
    Problem,
    _check_settings,
    closest,
    load_spec,
    parse_yaml,
)
from mlrecon.runtime.stage import ANY, InputPort, Stage, registry

KNOWN_SETTINGS = ("seed", "record", "probe")


@dataclasses.dataclass
class Node:
    """A validated stage of a graph.

    Attributes
    ----------
    index : int
        Position in the graph file (the fixed delivery order).
    name, uses : str
    cls : type of Stage
    params : dict
        Validated params with defaults filled in and ``path`` params resolved to absolute paths.
    inputs, outputs : dict
        port -> channel.
    ports : dict
        port -> effective :class:`InputPort` (graph ``cadence``/``policy``/``queue`` applied).
    on_error : {"stop", "skip", "restart"}
    loc : Loc
        Position of the stage entry.
    """

    index: int
    name: str
    uses: str
    cls: type[Stage]
    params: dict[str, Any]
    inputs: dict[str, str]
    outputs: dict[str, str]
    ports: dict[str, InputPort]
    on_error: str
    loc: Loc


@dataclasses.dataclass
class Graph:
    """A validated graph, ready for the scheduler.

    Attributes
    ----------
    file : str
    base_dir : Path
        Folder of the graph file.
    settings : dict
        Top-level settings (``probe.mesh`` resolved to an absolute path).
    seed : int
    record : list of str or None
        Channels to record (None = all).
    nodes : list of Node
        In file order.
    order : list of int
        Node indices in topological order (feedback edges ignored; ties in file order).
    channel_types : dict
        channel -> payload class (``object`` where unknown).
    writers : dict
        channel -> node index of its writer.
    from_recording : dict
        channel -> schema name, the recording's channels that stages read or that are recorded through
        (channels a stage writes shadow the recording's).
    """

    file: str
    base_dir: Path
    settings: dict[str, Any]
    seed: int
    record: list[str] | None
    nodes: list[Node]
    order: list[int]
    channel_types: dict[str, type]
    writers: dict[str, int]
    from_recording: dict[str, str]

    def node(self, name: str) -> Node:
        return next(n for n in self.nodes if n.name == name)

    def subscribers(self) -> dict[str, list[tuple[int, str]]]:
        """channel -> [(node index, port)] in file order, then port order."""
        subs: dict[str, list[tuple[int, str]]] = {}
        for n in self.nodes:
            for port, ch in n.inputs.items():
                subs.setdefault(ch, []).append((n.index, port))
        return subs


def _type_name(t: type | None) -> str:
    if t is None or t is ANY:
        return "any"
    try:
        return f"{t.__name__} ({messages.schema_of(t)})"
    except KeyError:
        return t.__name__


def apply_sets(spec: GraphSpec, sets: list[str] | tuple[str, ...]) -> list[Problem]:
    """Apply ``--set STAGE.PARAM=VALUE`` / ``--set setting.key=VALUE`` overrides to ``spec`` in place.

    Values are parsed as (safe) YAML scalars or flow collections; problems name the ``--set`` argument.
    Relative paths given on the command line resolve against the working directory.
    """
    problems: list[Problem] = []
    names = {s.name: s for s in spec.stages}
    spec_cli = spec.from_cli
    for arg in sets:
        where = Loc(f"--set {arg}")
        if "=" not in arg:
            problems.append(Problem(where, "expected STAGE.PARAM=VALUE or SETTING.KEY=VALUE"))
            continue
        key, text = arg.split("=", 1)
        vdoc, vprob = parse_yaml(text, f"--set {arg}")
        if vprob:
            problems.extend(Problem(where, p.message) for p in vprob)
            continue
        value = vdoc.data
        stage = None
        for n in sorted(names, key=len, reverse=True):
            if key.startswith(n + "."):
                stage = names[n]
                break
        if stage is not None:
            param = key[len(stage.name) + 1 :]
            if not param or "." in param:
                problems.append(Problem(where, f"expected {stage.name}.PARAM=VALUE with one param name"))
                continue
            stage.params[param] = value
            path: Path_ = stage.path + ("params", param)
            spec.doc.mark(path, where)
            spec_cli.add(path)
            continue
        parts = tuple(key.split("."))
        if not all(parts) or (parts[0] not in spec.settings and parts[0] not in KNOWN_SETTINGS):
            cands = [s.name for s in spec.stages] + sorted(set(KNOWN_SETTINGS) | set(map(str, spec.settings)))
            problems.append(
                Problem(where, f"no stage or setting named {parts[0]!r}{closest(parts[0], cands)}")
            )
            continue
        node: Any = spec.settings
        bad = False
        for p in parts[:-1]:
            if not isinstance(node, dict):
                bad = True
                break
            node = node.setdefault(p, {})
        if bad or not isinstance(node, dict):
            problems.append(Problem(where, f"setting {'.'.join(parts[:-1])} is not a mapping"))
            continue
        node[parts[-1]] = value
        spec.doc.mark_missing(parts, where)
        spec.doc.mark(parts, where)
        spec_cli.add(parts)
        _check_settings(spec.doc, {parts[0]: spec.settings[parts[0]]}, problems)
    return problems


def _resolve(spec: GraphSpec, path: Path_, value: str) -> str:
    base = Path.cwd() if path in spec.from_cli else spec.base_dir
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def _check_params(spec: GraphSpec, s: Any, cls: type[Stage], problems: list[Problem]) -> dict[str, Any]:
    doc = spec.doc
    out: dict[str, Any] = {}
    for pname, value in s.params.items():
        ppath = s.path + ("params", pname)
        decl = cls.params.get(pname)
        if decl is None:
            problems.append(
                Problem(
                    doc.loc(ppath, key=True),
                    f"stage {s.name!r} ({s.uses}) has no param {pname!r}{closest(pname, tuple(cls.params))}",
                )
            )
            continue
        msg = decl.check(value)
        if msg is not None:
            problems.append(Problem(doc.loc(ppath), f"param {pname!r} of stage {s.name!r}: {msg}"))
            continue
        if decl.path and isinstance(value, str):
            value = _resolve(spec, ppath, value)
        if decl.type is float and isinstance(value, int):
            value = float(value)
        out[pname] = value
    for pname, decl in cls.params.items():
        if pname in out or pname in s.params:
            continue
        if decl.required:
            problems.append(
                Problem(
                    doc.loc(s.path + ("params",)) if "params" in _raw(spec, s) else doc.loc(s.path),
                    f"stage {s.name!r} ({s.uses}) needs param {pname!r}: {decl.doc or decl.type.__name__}",
                )
            )
        else:
            out[pname] = decl.default
    return out


def _raw(spec: GraphSpec, s: Any) -> dict[str, Any]:
    try:
        raw = spec.doc.data["stages"][s.index]
        return raw if isinstance(raw, dict) else {}
    except (KeyError, IndexError, TypeError):
        return {}


def _sccs(n: int, edges: dict[int, list[int]]) -> list[list[int]]:
    """Strongly connected components (Tarjan, iterative)."""
    index = 0
    idx: dict[int, int] = {}
    low: dict[int, int] = {}
    on: set[int] = set()
    stack: list[int] = []
    out: list[list[int]] = []
    for root in range(n):
        if root in idx:
            continue
        work = [(root, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                idx[v] = low[v] = index
                index += 1
                stack.append(v)
                on.add(v)
            succ = edges.get(v, [])
            if i < len(succ):
                work.append((v, i + 1))
                w = succ[i]
                if w not in idx:
                    work.append((w, 0))
                elif w in on:
                    low[v] = min(low[v], idx[w])
                continue
            for w in succ:
                if w in on:
                    low[v] = min(low[v], low[w])
            if low[v] == idx[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                out.append(sorted(comp))
    return out


def validate_spec(
    spec: GraphSpec,
    recording_channels: dict[str, str] | None = None,
    stages: dict[str, type[Stage]] | None = None,
) -> tuple[Graph | None, list[Problem]]:
    """Check a (``--set``-applied) spec against the registry.

    Parameters
    ----------
    spec : GraphSpec
    recording_channels : dict or None
        The input recording's channel -> schema name; ``{}`` for no recording; None when unknown (then inputs
        that no stage writes are assumed to come from a recording and are not reported).
    stages : dict, optional
        Stage registry (default :func:`mlrecon.runtime.stage.registry`).
    """
    reg = registry() if stages is None else stages
    doc = spec.doc
    problems: list[Problem] = []
    nodes: list[Node] = []
    seen: dict[str, Any] = {}
    for s in spec.stages:
        if s.name in seen:
            first = doc.loc(seen[s.name].path + ("name",))
            problems.append(
                Problem(
                    doc.loc(s.path + ("name",)),
                    f"duplicate stage name {s.name!r} (first used at line {first.line})",
                )
            )
            continue
        seen[s.name] = s
        cls = reg.get(s.uses)
        if cls is None:
            problems.append(
                Problem(
                    doc.loc(s.path + ("uses",)),
                    f"unknown stage type {s.uses!r}{closest(s.uses, sorted(reg))}",
                )
            )
            continue
        params = _check_params(spec, s, cls, problems)
        ports: dict[str, InputPort] = {}
        for port in s.inputs:
            ip = cls.input_spec(port)
            if ip is None:
                problems.append(
                    Problem(
                        doc.loc(s.path + ("inputs", port), key=True),
                        f"stage {s.name!r} ({s.uses}) "
                        f"has no input port {port!r}{closest(port, tuple(cls.inputs))}",
                    )
                )
                continue
            repl: dict[str, Any] = {}
            if port in s.cadence:
                repl["cadence_hz"] = s.cadence[port]
            if port in s.policy:
                repl["policy"] = s.policy[port]
            if port in s.queue:
                repl["queue"] = s.queue[port]
            ports[port] = dataclasses.replace(ip, **repl) if repl else ip
        for key in ("cadence", "policy", "queue"):
            for port in getattr(s, key):
                if port not in s.inputs:
                    problems.append(
                        Problem(
                            doc.loc(s.path + (key, port), key=True),
                            f"{key} names port {port!r}, "
                            f"which is not among the stage's wired inputs"
                            f"{closest(port, tuple(s.inputs))}",
                        )
                    )
        for port in s.outputs:
            if port not in cls.outputs:
                problems.append(
                    Problem(
                        doc.loc(s.path + ("outputs", port), key=True),
                        f"stage {s.name!r} "
                        f"({s.uses}) has no output port {port!r}{closest(port, tuple(cls.outputs))}",
                    )
                )
        for port, ip in cls.inputs.items():
            if port not in s.inputs and not ip.optional:
                problems.append(
                    Problem(
                        doc.loc(s.path + ("inputs",))
                        if "inputs" in _raw(spec, s)
                        else doc.loc(s.path + ("name",)),
                        f"stage {s.name!r} ({s.uses}) needs input port {port!r} wired to a channel"
                        f" ({_type_name(ip.type)})",
                    )
                )
        nodes.append(
            Node(
                len(nodes),
                s.name,
                s.uses,
                cls,
                params,
                {p: c for p, c in s.inputs.items() if p in ports},
                {p: c for p, c in s.outputs.items() if p in cls.outputs},
                ports,
                s.on_error,
                doc.loc(s.path),
            )
        )
    spec_of = {n.name: seen[n.name] for n in nodes}

    # writers and channel types
    writers: dict[str, int] = {}
    for n in nodes:
        for port, ch in n.outputs.items():
            if ch == STATS_CHANNEL:
                problems.append(
                    Problem(
                        doc.loc(spec_of[n.name].path + ("outputs", port)),
                        f"{STATS_CHANNEL} is written by the runtime; stage {n.name!r} may not write it",
                    )
                )
                continue
            if ch in writers:
                other = nodes[writers[ch]]
                oloc = doc.loc(spec_of[other.name].path + ("outputs",) + (_port_of(other.outputs, ch),))
                problems.append(
                    Problem(
                        doc.loc(spec_of[n.name].path + ("outputs", port)),
                        f"channel {ch} is written by both {other.name!r} (line {oloc.line}) and {n.name!r}",
                    )
                )
            else:
                writers[ch] = n.index
    rec = recording_channels
    ch_types: dict[str, type] = {}
    if rec:
        for ch, schema in rec.items():
            codec = messages.BY_SCHEMA.get(schema)
            if codec is not None and ch not in writers:
                ch_types[ch] = codec.payload
    for ch, w in writers.items():
        ch_types[ch] = nodes[w].cls.outputs[_port_of(nodes[w].outputs, ch)].type
    # infer the type of ANY outputs from the stage's inputs (to a fixpoint)
    for _ in range(len(nodes) + 1):
        changed = False
        for n in nodes:
            for ch in n.outputs.values():
                if ch_types.get(ch) is not ANY:
                    continue
                ins = {ch_types.get(c, ANY) for c in n.inputs.values()}
                if len(ins) == 1 and (t := next(iter(ins))) is not ANY:
                    ch_types[ch] = t
                    changed = True
        if not changed:
            break

    # inputs: fed, and fed with the right type
    for n in nodes:
        s = spec_of[n.name]
        for port, ch in n.inputs.items():
            ip = n.ports[port]
            loc = doc.loc(s.path + ("inputs", port))
            if ch not in writers:
                if rec is None:
                    continue
                if ch not in rec:
                    if ip.optional:
                        continue
                    lacks = (
                        "the input recording lacks it"
                        if recording_channels
                        else "no input recording is given"
                    )
                    problems.append(
                        Problem(
                            loc,
                            f"input {port!r} of stage {n.name!r} reads {ch}, which no stage "
                            f"writes and {lacks}",
                        )
                    )
                    continue
                if rec[ch] not in messages.BY_SCHEMA:
                    problems.append(
                        Problem(
                            loc,
                            f"input {port!r} of stage {n.name!r} reads {ch}, whose schema "
                            f"{rec[ch]!r} in the recording mlrecon cannot decode",
                        )
                    )
                    continue
            t = ch_types.get(ch, ANY)
            if ip.type is not ANY and t is not ANY and t is not ip.type:
                by = f"written by {nodes[writers[ch]].name!r}" if ch in writers else "in the input recording"
                problems.append(
                    Problem(
                        loc,
                        f"input {port!r} of stage {n.name!r} expects {_type_name(ip.type)} but "
                        f"{ch} carries {_type_name(t)} ({by})",
                    )
                )

    # record list
    record = spec.record
    if record is not None and rec is not None:
        for i, ch in enumerate(record):
            if ch not in writers and ch not in rec and ch != STATS_CHANNEL:
                problems.append(
                    Problem(
                        doc.loc(("record", i)),
                        f"record lists {ch}, which no stage writes and the input recording lacks",
                    )
                )

    # cycles (feedback edges do not count)
    edges: dict[int, list[int]] = {}
    for n in nodes:
        for port, ch in n.inputs.items():
            if ch in writers and not n.ports[port].feedback:
                edges.setdefault(writers[ch], []).append(n.index)
    for comp in _sccs(len(nodes), edges):
        if len(comp) == 1 and comp[0] not in edges.get(comp[0], []):
            continue
        head = nodes[comp[0]]
        cyc = " -> ".join([nodes[i].name for i in comp] + [head.name])
        loop_port = next(
            (
                p
                for p, c in head.inputs.items()
                if c in writers and writers[c] in comp and not head.ports[p].feedback
            ),
            None,
        )
        loc = doc.loc(spec_of[head.name].path + (("inputs", loop_port) if loop_port else ("name",)))
        problems.append(
            Problem(
                loc,
                f"cycle between stages {cyc}; break it or read the loop-closing channel "
                f"through a feedback port",
            )
        )

    # settings: resolve probe.mesh
    settings = dict(spec.settings)
    probe = settings.get("probe")
    if isinstance(probe, dict) and isinstance(probe.get("mesh"), str):
        settings["probe"] = {**probe, "mesh": _resolve(spec, ("probe", "mesh"), probe["mesh"])}

    if problems:
        problems.sort(key=_order)
        return None, problems

    # topological order (Kahn, ties in file order)
    indeg = {n.index: 0 for n in nodes}
    for _src, dsts in edges.items():
        for d in dsts:
            indeg[d] += 1
    ready = [i for i, d in indeg.items() if d == 0]
    heapq.heapify(ready)
    order: list[int] = []
    while ready:
        v = heapq.heappop(ready)
        order.append(v)
        for d in edges.get(v, []):
            indeg[d] -= 1
            if indeg[d] == 0:
                heapq.heappush(ready, d)
    from_rec: dict[str, str] = {}
    if rec:
        read = {ch for n in nodes for ch in n.inputs.values()}
        for ch, schema in rec.items():
            if ch in writers:
                continue
            if ch in read or record is None or ch in record:
                from_rec[ch] = schema
    graph = Graph(
        spec.file,
        spec.base_dir,
        settings,
        spec.seed,
        record,
        nodes,
        order,
        {c: t for c, t in ch_types.items()},
        writers,
        from_rec,
    )
    return graph, []


def _order(p: Problem) -> tuple[bool, str, int, int]:
    """File problems by position first, then ``--set`` problems in argument order."""
    cli = p.loc.file.startswith("--set")
    return (cli, "" if cli else p.loc.file, p.loc.line, p.loc.column)


def _port_of(ports: dict[str, str], channel: str) -> str:
    return next(p for p, c in ports.items() if c == channel)


def check(
    path: str | Path,
    sets: list[str] | tuple[str, ...] = (),
    recording_channels: dict[str, str] | None = None,
    stages: dict[str, type[Stage]] | None = None,
) -> tuple[Graph | None, list[Problem]]:
    """Load, override and validate a graph file; returns the graph or every problem found."""
    spec, problems = load_spec(path)
    if spec is None:
        return None, problems
    problems += apply_sets(spec, sets)
    graph, more = validate_spec(spec, recording_channels, stages)
    problems += more
    if problems:
        return None, sorted(problems, key=_order)
    return graph, []


def load(
    path: str | Path,
    sets: list[str] | tuple[str, ...] = (),
    recording_channels: dict[str, str] | None = None,
    stages: dict[str, type[Stage]] | None = None,
) -> Graph:
    """Like :func:`check` but raises :class:`~mlrecon.runtime.graph.GraphError` listing all problems."""
    graph, problems = check(path, sets, recording_channels, stages)
    if graph is None:
        raise GraphError(problems)
    return graph
