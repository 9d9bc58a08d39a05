"""The twin test: a pose against its 180-degree twin about the probe axis, on the differing pixels."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.render.mesh import make_box
from mlrecon.track.testscene import TestScene
from mlrecon.track.twin import twin_costs

FLIP = make_T(so3_exp(np.array([0.0, 0.0, np.pi])), np.zeros(3))
POSES = (
    (-0.04, [0.2, 0.1, 0.5]),
    (0.05, [-0.1, 0.25, -1.2]),
    (0.0, [0.0, 0.3, 2.5]),
    (0.02, [0.1, -0.2, 0.0]),
)


def test_true_pose_beats_its_twin() -> None:
    sc = TestScene(width=320, height=240)
    rng = np.random.default_rng(3)
    for x, tilt in POSES:
        f = sc.render(sc.probe_pose_W(x, 0.0, np.array(tilt)), rng)
        c_true, c_twin, n = twin_costs(sc.probe, f.T_C_P, f.T_C_P @ FLIP, f.mask, f.depth, sc.K, f.color)
        assert n > 0
        assert c_true < c_twin
        # symmetric in its arguments
        c2_twin, c2_true, n2 = twin_costs(sc.probe, f.T_C_P @ FLIP, f.T_C_P, f.mask, f.depth, sc.K, f.color)
        assert n2 == n and np.isclose(c2_true, c_true) and np.isclose(c2_twin, c_twin)


def test_without_colour_the_geometry_decides() -> None:
    sc = TestScene(width=640, height=480)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.2, 0.4])), np.random.default_rng(4))
    c_true, c_twin, n = twin_costs(sc.probe, f.T_C_P, f.T_C_P @ FLIP, f.mask, f.depth, sc.K)
    assert n > 0 and c_true < c_twin


def test_a_symmetric_object_has_no_differing_pixels() -> None:
    sc = TestScene(width=320, height=240, hand=False)
    box = make_box((0.04, 0.02, 0.12), (0.0, 0.0, -0.06))
    T = sc.T_C_W @ sc.probe_pose_W(0.0, 0.0, np.array([0.1, 0.2, 0.3]))
    m = np.zeros((240, 320), bool)
    d = np.zeros((240, 320), np.float32)
    assert twin_costs(box, T, T @ FLIP, m, d, sc.K) == (0.0, 0.0, 0)


def test_blank_colour_frames() -> None:
    from mlrecon.track.frame_check import blank_color

    sc = TestScene(width=160, height=120)
    f = sc.render(sc.probe_pose_W(0.0, 0.0), np.random.default_rng(0))
    assert not blank_color(f.color)
    assert blank_color(np.zeros((120, 160, 3), np.uint8))
    noisy = np.clip(np.random.default_rng(1).normal(250, 1.5, (120, 160, 3)), 0, 255).astype(np.uint8)
    assert blank_color(noisy)  # saturated white with sensor noise
    noisy[::50, ::50] = 0  # a few dead pixels do not make a picture
    assert blank_color(noisy)
    assert blank_color(np.zeros((0, 0, 3), np.uint8))


def test_depth_holes_that_fit_neither_rendering_do_not_vote() -> None:
    """The pixels that tell a pose from its twin, put in a depth hole (no measurement) and painted skin
    colour (the hand's fingers beside the probe in their own depth shadow), tell nothing: they are left
    out instead of counting as "the true pose's part is not there". In a hole that shows the part's own
    colour they still decide."""
    from mlrecon.render.rasterizer import render
    from mlrecon.track.twin import _differing, twin_pixels

    sc = TestScene(width=640, height=480, hand=False)
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.3, 2.5])), np.random.default_rng(0))
    T = f.T_C_P
    own, twin, n = twin_costs(sc.probe, T, T @ FLIP, f.mask, f.depth, sc.K, f.color)
    assert n >= 20 and twin - own > 0.1  # the ridge in plain view decides
    ra, rb = render(sc.probe, T, sc.K, 640, 480), render(sc.probe, T @ FLIP, sc.K, 640, 480)
    differ = ndimage.binary_dilation(_differing(ra, rb, 0.002, 45.0), iterations=2)  # and the 1-px tolerance
    holes = f.depth.copy()
    holes[differ] = 0.0
    skin = f.color.copy()
    skin[differ] = (205, 150, 120)
    own_h, twin_h, n_h = twin_costs(sc.probe, T, T @ FLIP, f.mask, holes, sc.K, skin)
    assert n_h == 0
    assert twin_pixels(sc.probe, T, T @ FLIP, holes, sc.K, color=skin, mask=f.mask)[1] == n_h
    assert twin_pixels(sc.probe, T, T @ FLIP, holes, sc.K)[1] > n_h  # without colour nothing is left out
    # the same holes showing the probe's own colours: still the true pose
    own_c, twin_c, n_c = twin_costs(sc.probe, T, T @ FLIP, f.mask, holes, sc.K, f.color)
    assert n_c >= 0.5 * n and twin_c - own_c > 0.1
