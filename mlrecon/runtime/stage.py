"""The stage contract: ports, params, the stage base class and the stage registry.

A stage is a small class in the style of a Holoscan operator: it declares typed input and output ports and a
params schema as class attributes, and it has one method, :meth:`Stage.process`, that turns one received
message into the messages it emits. It keeps whatever state it needs, but touches no clock, no global random
state and no file of its own: time comes from message log times, randomness from ``context.rng``, files from
``context.resolve_path``. That is what makes replay deterministic.

Built-in stages live in modules under :mod:`mlrecon.stages` and register themselves with
:func:`register_stage`; third-party packages add stage classes through the ``mlrecon.stages`` entry-point
group (each entry point names a :class:`Stage` subclass or a module that registers stages on import).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, ClassVar, Literal, NamedTuple

import numpy as np

QueuePolicy = Literal["block", "drop-oldest", "latest"]

_REQUIRED: Any = object()
REQUIRED: Any = _REQUIRED
"""Sentinel default of a param that the graph file must set."""

ANY: type = object
"""Port type of generic stages (``util.passthrough``, sinks): an input accepts any payload; an output of type
ANY carries the type of the stage's inputs (the validator infers it from the channels feeding the stage)."""


@dataclasses.dataclass(frozen=True)
class InputPort:
    """An input port.

    Parameters
    ----------
    type : type
        The payload class the port accepts (one of :mod:`mlrecon.runtime.messages`).
    doc : str
        What the port is for.
    policy : {"block", "drop-oldest", "latest"}
        Live-mode queue policy when the stage falls behind. Replay ignores it (every message is delivered).
    queue : int
        Live-mode queue capacity in messages.
    cadence_hz : float or None
        If set, the port consumes at most one message per ``1/cadence_hz`` seconds of *message* time (the
        first message at or after each tick); the rest are skipped deterministically, in replay and live
        alike.
        A graph file may override it per stage with the ``cadence`` key.
    optional : bool
        If true, nothing needs to feed the port.
    feedback : bool
        The port may close a cycle (a re-initialised pose fed back to the tracker). Cycle checks ignore edges
        into feedback ports; a message fed back at log time t reaches the stage after everything it already
        handled at t, so replay stays deterministic.
    """

    type: type
    doc: str = ""
    policy: QueuePolicy = "block"
    queue: int = 8
    cadence_hz: float | None = None
    optional: bool = False
    feedback: bool = False


@dataclasses.dataclass(frozen=True)
class OutputPort:
    """An output port emitting payloads of ``type``."""

    type: type
    doc: str = ""


@dataclasses.dataclass(frozen=True)
class Param:
    """A stage parameter.

    Parameters
    ----------
    type : type
        One of ``bool, int, float, str, list, dict``. An ``int`` is accepted where ``float`` is declared.
    default : Any
        Default value, or :data:`REQUIRED`.
    doc : str
        One line: what it means, with its unit.
    min, max : float, optional
        Inclusive bounds for numbers.
    choices : tuple, optional
        Allowed values.
    path : bool
        The value is a file path; relative paths resolve against the graph file's folder.
    """

    type: type
    default: Any = _REQUIRED
    doc: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple[Any, ...] | None = None
    path: bool = False

    @property
    def required(self) -> bool:
        return self.default is _REQUIRED

    def check(self, value: Any) -> str | None:
        """Return None if ``value`` is valid, else one sentence saying what was expected."""
        t = self.type
        ok = isinstance(value, t) and not (t is int and isinstance(value, bool))
        if t is float and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok:
            return f"expected {t.__name__}, got {type(value).__name__} {value!r}"
        if self.choices is not None and value not in self.choices:
            return f"expected one of {', '.join(map(repr, self.choices))}, got {value!r}"
        if self.min is not None and value < self.min:
            return f"expected at least {self.min}, got {value!r}"
        if self.max is not None and value > self.max:
            return f"expected at most {self.max}, got {value!r}"
        return None


@dataclasses.dataclass(frozen=True)
class Encoded:
    """A message still in its recorded encoding (schema name and protobuf bytes).

    Only stages that declare ``opaque = True`` ever receive one: the runtime skips decoding a recorded
    message when every stage reading its channel is opaque (it forwards or stores payloads unchanged).
    """

    schema: str
    data: bytes


class Out(NamedTuple):
    """One emitted message: output port name, log time (ns, the sensor time of the data) and payload."""

    port: str
    log_time_ns: int
    payload: Any


@dataclasses.dataclass
class StageContext:
    """What the runtime hands a stage: its only window on the world.

    Attributes
    ----------
    name : str
        The stage's unique name in the graph.
    rng : numpy.random.Generator
        Seeded per stage from the graph seed and the stage name; the only randomness a stage may use.
    settings : dict
        Top-level settings shared by several stages (for example ``{"probe": {"mesh": "..."}}``).
    base_dir : Path
        Folder of the graph file; relative paths resolve against it.
    cache_dir : Path
        Folder where a stage may keep derived data keyed by content hash (view models...).
    live : bool
        True in live and realtime modes.
    log : callable
        ``log(message)`` reports a warning through the runtime.
    inputs, outputs : dict
        The stage's port -> channel wiring from the graph file (sinks name what they write after it).
    write_roots : tuple of Path
        Folders a ``sink.*`` stage may write files under (see :meth:`writable_path`); empty = none.
    """

    name: str
    rng: np.random.Generator
    settings: dict[str, Any] = dataclasses.field(default_factory=dict)
    base_dir: Path = Path(".")
    cache_dir: Path = Path(".mlrecon-cache")
    live: bool = False
    log: Callable[[str], None] = print
    inputs: dict[str, str] = dataclasses.field(default_factory=dict)
    outputs: dict[str, str] = dataclasses.field(default_factory=dict)
    write_roots: tuple[Path, ...] = ()

    def resolve_path(self, path: str | Path) -> Path:
        """Resolve ``path`` against the graph file's folder (absolute paths are kept)."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self.base_dir / p).resolve()

    def writable_path(self, path: str | Path) -> Path:
        """Resolve ``path`` like :meth:`resolve_path` and check it lies under one of ``write_roots``.

        Raises
        ------
        StageConfigError
            If the resolved path (symlinks followed) is outside every allowed folder.
        """
        p = self.resolve_path(path).resolve()
        for root in self.write_roots:
            if p.is_relative_to(Path(root).resolve()):
                return p
        allowed = ", ".join(str(r) for r in self.write_roots) or "none"
        raise StageConfigError(
            f"stage {self.name!r} may not write {p}: it is outside the allowed folders ({allowed})"
        )

    def setting(self, dotted: str, default: Any = None) -> Any:
        """Look up a top-level setting such as ``"probe.mesh"``."""
        node: Any = self.settings
        for key in dotted.split("."):
            if not isinstance(node, dict) or key not in node:
                return default
            node = node[key]
        return node


class Stage:
    """Base class of every stage.

    Subclasses set ``inputs``, ``outputs`` and ``params`` class attributes, and implement :meth:`process`
    (stages with inputs) or :meth:`generate` (sources). They may override :meth:`setup` (load models, check
    files: raise :class:`StageConfigError` with one clear sentence on bad configuration) and :meth:`finish`
    (emit what is owed at end of stream, for example an offline refiner's whole sequence or a volume).

    ``self.params`` holds the validated params (defaults filled in), ``self.context`` the
    :class:`StageContext`.
    """

    type_name: ClassVar[str] = ""
    inputs: ClassVar[dict[str, InputPort]] = {}
    outputs: ClassVar[dict[str, OutputPort]] = {}
    params: ClassVar[dict[str, Param]] = {}
    opaque: ClassVar[bool] = False
    """True for stages that never look inside payloads (pass-through, recording sinks): they may receive
    :class:`Encoded` messages, which saves decoding what nobody reads."""
    variadic_inputs: ClassVar[InputPort | None] = None
    """If set, the graph may wire input ports of any name not in ``inputs``; each gets this spec."""

    def __init__(self, params: dict[str, Any], context: StageContext) -> None:
        self.params = params  # type: ignore[misc]
        self.context = context

    @property
    def name(self) -> str:
        return self.context.name

    @property
    def config(self) -> dict[str, Any]:
        """The validated param values (the dict ``self.params``, typed as values for type checkers)."""
        values: dict[str, Any] = self.params  # type: ignore[assignment]
        return values

    def setup(self) -> None:
        """Called once before the first message."""

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        """Handle one message received on ``port``; return (or yield) the messages to emit."""
        return ()

    def generate(self) -> Iterator[Out]:
        """Sources only: yield messages in non-decreasing log time."""
        return iter(())

    def finish(self) -> Iterable[Out]:
        """Called once at end of stream; return the messages still owed."""
        return ()

    def written_files(self) -> list[Path]:
        """Files this stage wrote (sinks), for the run's summary of where its outputs are."""
        return []

    def close(self) -> None:
        """Release what :meth:`setup` acquired (a sink's open file). The runtime calls it once at the very
        end, also after a failure or an interrupt, and when ``on_error: restart`` replaces the instance."""

    @classmethod
    def is_source(cls) -> bool:
        return not cls.inputs and cls.variadic_inputs is None

    @classmethod
    def input_spec(cls, port: str) -> InputPort | None:
        """The spec of input ``port`` (a declared one or the variadic spec), None if the port is unknown."""
        spec = cls.inputs.get(port)
        return spec if spec is not None else cls.variadic_inputs


class StageConfigError(Exception):
    """Bad configuration of a stage (a missing file, an unusable model): one sentence, no traceback."""


class StageError(Exception):
    """A stage failed while processing a message."""


_REGISTRY: dict[str, type[Stage]] = {}


def register_stage(type_name: str) -> Callable[[type[Stage]], type[Stage]]:
    """Class decorator: register a :class:`Stage` subclass under ``type_name`` (e.g. ``"track.icg"``)."""

    def deco(cls: type[Stage]) -> type[Stage]:
        if type_name in _REGISTRY and _REGISTRY[type_name] is not cls:
            raise ValueError(f"stage type {type_name!r} is registered twice")
        cls.type_name = type_name
        _REGISTRY[type_name] = cls
        return cls

    return deco


_LOADED = False
REGISTRY_ERRORS: list[str] = []
"""Entry points of the ``mlrecon.stages`` group that failed to load (``mlrecon stages`` shows them)."""


def registry() -> dict[str, type[Stage]]:
    """All stage types: the built-in ones in :mod:`mlrecon.stages` and those of the ``mlrecon.stages``
    entry-point group. Graph files can name only these; they never import arbitrary modules."""
    global _LOADED
    if not _LOADED:
        _LOADED = True
        import importlib
        import pkgutil
        from importlib.metadata import entry_points

        import mlrecon.stages as builtin

        for mod in sorted(pkgutil.iter_modules(builtin.__path__), key=lambda m: m.name):
            importlib.import_module(f"mlrecon.stages.{mod.name}")
        for ep in entry_points(group="mlrecon.stages"):
            try:
                obj = ep.load()
                if isinstance(obj, type) and issubclass(obj, Stage) and obj.type_name not in _REGISTRY:
                    register_stage(ep.name)(obj)
            except Exception as e:  # noqa: BLE001 - a broken plugin must not break every command
                REGISTRY_ERRORS.append(f"entry point {ep.name} = {ep.value}: {type(e).__name__}: {e}")
    return dict(_REGISTRY)
