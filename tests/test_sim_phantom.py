"""Phantoms A/B/C: inclusion counts and placement, label volume vs analytic labels, dome surface."""

from __future__ import annotations

import numpy as np
import pytest

from mlrecon.errors import UserError
from mlrecon.sim.phantom import Cylinder, Ellipsoid, make_phantom
from mlrecon.sim.surface import DomeSurface


@pytest.mark.parametrize("name,kind,n", [("A", Ellipsoid, 8), ("B", Cylinder, 4), ("C", Ellipsoid, 4)])
def test_inclusions(name: str, kind: type, n: int) -> None:
    ph = make_phantom(name, seed=3)
    assert len(ph.inclusions) == n and all(isinstance(i, kind) for i in ph.inclusions)
    for inc in ph.inclusions:
        if isinstance(inc, Ellipsoid):
            top = float(ph.surface.height_at(inc.center[0], inc.center[1]))
            assert top - inc.center[2] > inc.radii.max()  # fully below the surface
            assert inc.center[2] > inc.radii.max()  # above the bottom
        else:
            assert 0.0 < inc.point[2] < ph.size[2]


def test_label_volume_matches_analytic_labels() -> None:
    ph = make_phantom("B", seed=1)
    vol = ph.label_volume(0.001)
    rng = np.random.default_rng(0)
    idx = [rng.integers(0, s, 20000) for s in vol.data.shape]
    pts = vol.origin + vol.spacing * np.stack([idx[2], idx[1], idx[0]], 1)
    lab, _ = ph.labels_at(pts)
    assert np.array_equal(lab, vol.data[idx[0], idx[1], idx[2]])
    assert (vol.data == 3).sum() > 1000  # the vessels are in the volume
    assert vol.frame_id == "phantom" and np.allclose(vol.direction, np.eye(3))


def test_every_lesion_in_volume_and_seeded() -> None:
    ph = make_phantom("A", seed=2)
    vol = ph.label_volume(0.001)
    z, y, x = np.nonzero(vol.data == 2)
    pts = vol.origin + vol.spacing * np.stack([x, y, z], 1)
    _, inst = ph.labels_at(pts)
    assert set(np.unique(inst)) == set(range(1, 9))
    again = make_phantom("A", seed=2)
    assert all(
        np.array_equal(a.center, b.center) for a, b in zip(ph.inclusions, again.inclusions, strict=True)
    )
    other = make_phantom("A", seed=3)
    assert not np.array_equal(ph.inclusions[0].center, other.inclusions[0].center)


def test_dome_normals_are_gradients() -> None:
    d = DomeSurface()
    x, y = np.array([0.03, -0.05, 0.0]), np.array([0.02, 0.01, -0.06])
    e = 1e-6
    gx = (d.height_at(x + e, y) - d.height_at(x - e, y)) / (2 * e)
    gy = (d.height_at(x, y + e) - d.height_at(x, y - e)) / (2 * e)
    n = np.stack([-gx, -gy, np.ones_like(gx)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.allclose(d.normal_at(x, y), n, atol=1e-6)
    ph = make_phantom("C")
    assert ph.size[2] == pytest.approx(d.base + d.dome)
    lab, _ = ph.labels_at(np.array([[0.0, 0.0, d.base + d.dome - 0.001], [0.1, 0.08, d.base + 0.01]]))
    assert list(lab) == [1, 0]  # under the apex: tissue; beside the dome above the rim: air


def test_unknown_phantom() -> None:
    with pytest.raises(UserError, match="phantom"):
        make_phantom("D")
