"""Drawing a validated graph as Mermaid or Graphviz dot text."""

from __future__ import annotations

from mlrecon.runtime.validate import Graph

_REC = "recording"


def _id(name: str) -> str:
    return "n_" + "".join(c if c.isalnum() else "_" for c in name)


def edges(graph: Graph) -> list[tuple[str, str, str, bool]]:
    """(from, to, channel, feedback) for every wired input; ``from`` is ``"recording"`` for channels that no
    stage writes."""
    out = []
    for n in graph.nodes:
        for port, ch in n.inputs.items():
            w = graph.writers.get(ch)
            src = graph.nodes[w].name if w is not None else _REC
            out.append((src, n.name, ch, n.ports[port].feedback))
    return out


def to_mermaid(graph: Graph) -> str:
    """A ``flowchart LR`` with one box per stage (name and type) and one edge per wired input."""
    lines = ["flowchart LR"]
    es = edges(graph)
    if any(e[0] == _REC for e in es):
        lines.append(f'  {_id(_REC)}[("input recording")]')
    for n in graph.nodes:
        lines.append(f'  {_id(n.name)}["{n.name}<br/><small>{n.uses}</small>"]')
    for src, dst, ch, fb in es:
        arrow = "-.->" if fb else "-->"
        lines.append(f'  {_id(src)} {arrow}|"{ch}"| {_id(dst)}')
    return "\n".join(lines)


def to_dot(graph: Graph) -> str:
    """A Graphviz ``digraph``; feedback edges are dashed."""
    lines = ["digraph pipeline {", "  rankdir=LR;", "  node [shape=box, fontname=Helvetica];"]
    es = edges(graph)
    if any(e[0] == _REC for e in es):
        lines.append(f'  {_id(_REC)} [label="input recording", shape=cylinder];')
    for n in graph.nodes:
        lines.append(f'  {_id(n.name)} [label="{n.name}\\n{n.uses}"];')
    for src, dst, ch, fb in es:
        style = ", style=dashed" if fb else ""
        lines.append(f'  {_id(src)} -> {_id(dst)} [label="{ch}"{style}];')
    lines.append("}")
    return "\n".join(lines)
