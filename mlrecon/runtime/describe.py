"""A JSON-able description of stage types (for ``mlrecon stages`` and the docs)."""

from __future__ import annotations

from typing import Any

from mlrecon.runtime import messages
from mlrecon.runtime.stage import ANY, InputPort, OutputPort, Param, Stage


def schema_name(t: type) -> str:
    """Schema of a port type: ``"foxglove.RawImage"``..., ``"any"`` for generic ports."""
    if t is ANY:
        return "any"
    try:
        return messages.schema_of(t)
    except KeyError:
        return t.__name__


def _json_default(v: Any) -> Any:
    return v if isinstance(v, (bool, int, float, str, list, dict, type(None))) else repr(v)


def describe_input(p: InputPort) -> dict[str, Any]:
    return {
        "type": p.type.__name__ if p.type is not ANY else "any",
        "schema": schema_name(p.type),
        "doc": p.doc,
        "policy": p.policy,
        "queue": p.queue,
        "cadence_hz": p.cadence_hz,
        "optional": p.optional,
        "feedback": p.feedback,
    }


def describe_output(p: OutputPort) -> dict[str, Any]:
    return {
        "type": p.type.__name__ if p.type is not ANY else "any",
        "schema": schema_name(p.type),
        "doc": p.doc,
    }


def describe_param(p: Param) -> dict[str, Any]:
    return {
        "type": p.type.__name__,
        "required": p.required,
        "default": None if p.required else _json_default(p.default),
        "doc": p.doc,
        "min": p.min,
        "max": p.max,
        "choices": list(p.choices) if p.choices is not None else None,
        "path": p.path,
    }


def describe(cls: type[Stage]) -> dict[str, Any]:
    """Ports, message types and params of one stage class."""
    doc = " ".join((cls.__doc__ or "").split())
    return {
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "doc": doc,
        "source": cls.is_source(),
        "inputs": {k: describe_input(v) for k, v in cls.inputs.items()},
        "variadic_inputs": describe_input(cls.variadic_inputs) if cls.variadic_inputs is not None else None,
        "outputs": {k: describe_output(v) for k, v in cls.outputs.items()},
        "params": {k: describe_param(v) for k, v in cls.params.items()},
    }


def describe_registry(reg: dict[str, type[Stage]]) -> dict[str, dict[str, Any]]:
    return {name: describe(reg[name]) for name in sorted(reg)}
