"""Write an STL of a convex-array probe unlike the default one, for checking the chain on another mesh.

The shape (:func:`mlrecon.render.mesh.make_convex_probe`): a lens curved along the array (radius 60 mm,
62 mm wide), a 60-66 x 24-27 mm head, an elliptical handle, a cable and a 3 x 8 x 10 mm notch on one side
(the only part that breaks its half-turn symmetry).
No colours: an STL has none, so the simulator renders it in one grey and only the notch's shape tells a
pose from its 180-degree twin.

Usage::

    python scripts/convex_probe_stl.py OUT.stl
    mlrecon bench track -o mode=accuracy -o probe_mesh=OUT.stl --json

Development tool, not part of the pipeline.
"""

from __future__ import annotations

import sys

from mlrecon.render.mesh import make_convex_probe, save_stl

if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python scripts/convex_probe_stl.py OUT.stl")
    save_stl(sys.argv[1], make_convex_probe())
    print(sys.argv[1])
