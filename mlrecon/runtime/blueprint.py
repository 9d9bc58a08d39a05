"""The default Rerun blueprint: a 3D scene, 2D image views and a time-series view.

Entity paths follow :class:`mlrecon.runtime.rerun_sink.RerunSink`: a channel ``/a/b`` is the entity ``a/b``,
the camera intrinsics sit on ``camera`` (so ``camera/color`` and ``camera/depth`` project into 3D) and the
probe poses are ``probe/pose/...`` transforms in the camera frame, which is the world root.
"""

from __future__ import annotations

import rerun.blueprint as rrb

#: Subtrees that hold 2D-only or non-spatial data and should stay out of the 3D view.
#: (The hit-count cloud, /volume/coverage, would sit on the volume's own cloud; it stays in the entity tree.)
_NOT_3D = [
    "- /us/image/**",
    "- /truth/labels/**",
    "- /probe/mask/**",
    "- /runtime/**",
    "- /volume/coverage/**",
]


def default_blueprint(*, us_topic: str = "/us/image", labels_topic: str = "/truth/labels") -> rrb.Blueprint:
    """Return the default layout.

    Parameters
    ----------
    us_topic : str
        Channel of the B-mode frames (shown in 2D with the label slice overlaid).
    labels_topic : str
        Channel of the label slice aligned with ``us_topic``.

    Returns
    -------
    rerun.blueprint.Blueprint
        3D view of the camera, the probe and the ultrasound plane on the left; color, depth, probe mask and
        ultrasound 2D views in a grid; scalars (divergence distances, stage statistics) and text logs below.
    """
    us = "/" + us_topic.strip("/")
    labels = "/" + labels_topic.strip("/")
    view_3d = rrb.Spatial3DView(
        name="3D: camera, probe, ultrasound plane", origin="/", contents=["+ /**", *_NOT_3D]
    )
    views_2d = rrb.Grid(
        rrb.Spatial2DView(name="color", origin="/camera", contents=["+ /camera/color/**"]),
        rrb.Spatial2DView(name="depth", origin="/camera", contents=["+ /camera/depth/**"]),
        rrb.Spatial2DView(name="probe mask", origin="/", contents=["+ /probe/mask/**"]),
        rrb.Spatial2DView(name="ultrasound", origin="/", contents=[f"+ {us}/**", f"+ {labels}/**"]),
    )
    plots = rrb.Horizontal(
        rrb.TimeSeriesView(name="scalars", origin="/", contents=["+ /**"]),
        rrb.TextLogView(name="log", origin="/"),
    )
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(view_3d, views_2d, column_shares=[3, 2]), plots, row_shares=[3, 1]),
        collapse_panels=False,
    )
