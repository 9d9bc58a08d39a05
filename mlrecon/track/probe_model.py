"""The probe model the tracking chain works with: the mesh in the probe frame {P} and its view model."""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np

from mlrecon.errors import UserError
from mlrecon.render.mesh import Mesh, load_probe_stl, make_linear_probe
from mlrecon.runtime.stage import Stage, StageConfigError, StageContext


def probe_mesh_in_P(path: str | Path | None, frame: str = "auto") -> Mesh:
    """The probe mesh in {P}, metres.

    ``None`` gives the simulator's default generated probe (:func:`make_linear_probe`, already in {P}).
    A file is read as STL in millimetres and moved into {P} with
    :func:`mlrecon.render.mesh.probe_frame_from_mesh` (the rule the simulator uses for ``--probe-mesh``), or
    taken as it is with ``frame="as-is"`` (the simulator's ``--probe-mesh-frame as-is``).
    """
    if path is None:
        return make_linear_probe()
    return load_probe_stl(path, frame)


def probe_mesh_from_context(context: StageContext) -> Mesh:
    """The mesh named by the top-level ``probe.mesh`` setting (resolved against the graph's folder), in {P}
    by the rule named by ``probe.mesh_frame`` (``auto``, the default, or ``as-is``)."""
    p = context.setting("probe.mesh")
    frame = context.setting("probe.mesh_frame", "auto")
    if frame not in ("auto", "as-is"):
        raise StageConfigError(f"probe.mesh_frame: expected 'auto' or 'as-is', got {frame!r}")
    if p is None:
        return make_linear_probe()
    path = context.resolve_path(p)
    if not path.is_file():
        raise StageConfigError(f"probe.mesh: {path} is not a file (expected an STL of the probe in mm)")
    try:
        return probe_mesh_in_P(path, frame)
    except UserError as e:  # it names the file and what was expected
        raise StageConfigError(f"probe.mesh: {e}") from None
    except Exception as e:  # a broken STL: one sentence
        raise StageConfigError(f"probe.mesh: {path} could not be read as an STL probe mesh ({e})") from None


class TimeBuffer:
    """The last ``size`` payloads of one stream keyed by log time (ns), for pairing streams by time."""

    def __init__(self, size: int = 16) -> None:
        self.size = size
        self.items: dict[int, object] = {}

    def put(self, t: int, payload: object) -> None:
        self.items[t] = payload
        if len(self.items) > self.size:
            for k in sorted(self.items)[: len(self.items) - self.size]:
                del self.items[k]

    def get(self, t: int) -> object | None:
        return self.items.get(t)

    def latest_at_or_before(self, t: int) -> tuple[int, object] | None:
        ks = [k for k in self.items if k <= t]
        if not ks:
            return None
        k = max(ks)
        return k, self.items[k]


def intrinsics(K: np.ndarray) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a (3, 3) intrinsic matrix."""
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def param_values(stage: Stage) -> dict[str, Any]:
    """A stage's validated param values (``Stage.params`` is typed as the class's schema)."""
    return cast(dict[str, Any], stage.params)
