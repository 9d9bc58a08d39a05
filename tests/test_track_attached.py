"""The attached surface (the hand that moves with the probe): what it learns, what it refuses, and that the
tracker holds on to it."""

from __future__ import annotations

import dataclasses

import numpy as np

from mlrecon.geometry.transforms import make_T, rotation_angle, so3_exp
from mlrecon.render.mesh import make_box
from mlrecon.track.attached import AttachedConfig, AttachedSurface
from mlrecon.track.icg import ICGConfig, ICGTracker
from mlrecon.track.testscene import TestScene, cover_probe


def _box_distance(p: np.ndarray, center: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) of points to the surface of an axis-aligned box."""
    q = np.abs(p - center) - 0.5 * size
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    return outside + np.abs(inside)


def _surface(sc: TestScene) -> AttachedSurface:
    probe = sc.probe.vertices
    rng = np.random.default_rng(0)
    # dense samples of the probe surface: triangle points
    tri = sc.probe.vertices[sc.probe.faces]
    a, b = rng.random((2, len(tri) * 40, 1))
    k = np.repeat(np.arange(len(tri)), 40)
    flip = (a + b) > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    pts = tri[k, 0] + a * (tri[k, 1] - tri[k, 0]) + b * (tri[k, 2] - tri[k, 0])
    assert len(pts) > len(probe)
    return AttachedSurface(pts)


def test_learns_the_hand_and_not_the_phantom() -> None:
    rng = np.random.default_rng(1)
    sc = TestScene()
    att = _surface(sc)
    poses = sc.sweep(40, rng, length_m=0.10)
    for T in poses:
        f = sc.render(T, rng)
        att.update(f.T_C_P, f.depth, sc.K, dt=1.0 / 30.0)
    p, n, w = att.points()
    assert len(p) > 50
    assert np.all((w > 0) & (w <= 1))
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    # every learned point is on the hand box (model frame), none on the phantom or the table
    hand_c = 0.5 * (sc.hand.vertices.min(axis=0) + sc.hand.vertices.max(axis=0))
    hand_s = sc.hand.vertices.max(axis=0) - sc.hand.vertices.min(axis=0)
    d = _box_distance(p, hand_c, hand_s)
    assert np.percentile(d, 95) < 0.003


def test_a_still_probe_learns_nothing_in_front_of_its_face_and_free_space_is_cleared() -> None:
    rng = np.random.default_rng(2)
    sc = TestScene(hand=False)
    att = _surface(sc)
    T = sc.probe_pose_W(0.0, 0.0)
    for _ in range(30):
        f = sc.render(T, rng)
        att.update(f.T_C_P, f.depth, sc.K, dt=1.0 / 30.0)
    p, _, _ = att.points()
    # the phantom top around a still probe would stay in the same voxels: it is in front of the face plane
    assert len(p) == 0 or np.all(p[:, 2] < -AttachedConfig().face_clearance_m)
    # a block held beside the handle for a second is learned, then seen through once it is gone
    block = make_box((0.03, 0.03, 0.03), (0.045, 0.0, -0.08))
    sc2 = TestScene(hand=False)
    sc2.hand, sc2.with_hand = block, True
    for _ in range(30):
        f = sc2.render(T, rng)
        att.update(f.T_C_P, f.depth, sc.K, dt=1.0 / 30.0)
    n_learned = len(att.points()[0])
    assert n_learned > 10
    for _ in range(3):
        f = sc.render(T, rng)
        att.update(f.T_C_P, f.depth, sc.K, dt=1.0 / 30.0)
    assert len(att.points()[0]) < 0.2 * n_learned


def test_the_hand_holds_the_turn_about_the_axis_when_the_head_is_hidden(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """The hand is learned during a short sweep; then the probe turns about its axis at 60 deg/s while
    the head (the part whose shape shows the turn best) is hidden and the hand stays in view: with the
    attached surface the turn is followed within about a degree, without it several degrees are lost."""
    rng = np.random.default_rng(3)
    sc = TestScene()
    learn = sc.sweep(30, rng, length_m=0.03)
    turn = [
        learn[-1] @ make_T(so3_exp(np.array([0.0, 0.0, np.radians(2.0 * k)])), np.zeros(3))
        for k in range(1, 21)
    ]
    worst = {}
    for attached in (False, True):
        cfg = ICGConfig(motion_filter=True, min_support_fraction=0.08, occlusion_m=0.01, attached=attached)
        tr = ICGTracker(probe_vm, sc.K, cfg)
        f0 = sc.render(learn[0], rng)
        tr.reset(f0.T_C_P, f0.color)
        for T in learn[1:]:
            f = sc.render(T, rng)
            assert tr.track(f.color, f.depth).valid
        if attached:
            assert tr.attached is not None and len(tr.attached.points()[0]) > 100
        err = []
        for T in turn:
            f, vis = cover_probe(sc.render(T, rng), sc.K, 0.6, start=0.4, rim=1)
            assert vis < 0.5
            r = tr.track(f.color, f.depth)
            assert r.valid
            err.append(float(np.degrees(rotation_angle(r.T[:3, :3].T @ f.T_C_P[:3, :3]))))
        worst[attached] = max(err)
    assert worst[True] < 2.0
    assert worst[False] > 2.0 * worst[True]


def test_a_reset_with_depth_seeds_the_hand_at_once(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """With the depth of the reset frame the hand is attached from the first frame on (the frames right
    after a re-initialisation under a hand are the ones that need it); without it nothing is learned yet;
    and the seeded points lie on the hand box, not on the phantom."""
    rng = np.random.default_rng(4)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.15, 0.0])), rng)
    cfg = ICGConfig(motion_filter=True, min_support_fraction=0.08, occlusion_m=0.01, attached=True)
    plain = ICGTracker(probe_vm, sc.K, cfg)
    plain.reset(f.T_C_P, f.color)
    assert plain.attached is not None and len(plain.attached.points()[0]) == 0
    seeded = ICGTracker(probe_vm, sc.K, cfg)
    seeded.reset(f.T_C_P, f.color, f.depth)
    assert seeded.attached is not None
    p, _, w = seeded.attached.points()
    assert len(p) > 50 and np.all(w > 0)
    hand_c = 0.5 * (sc.hand.vertices.min(axis=0) + sc.hand.vertices.max(axis=0))
    hand_s = sc.hand.vertices.max(axis=0) - sc.hand.vertices.min(axis=0)
    assert np.percentile(_box_distance(p, hand_c, hand_s), 95) < 0.003
    off = ICGTracker(probe_vm, sc.K, dataclasses.replace(cfg, attached_seed_votes=0.0))
    off.reset(f.T_C_P, f.color, f.depth)
    assert off.attached is not None and len(off.attached.points()[0]) == 0


def test_the_hand_learns_only_where_the_probe_alone_fixes_the_turn(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """The learning gate is the rotation std of the probe's own evidence: in plain view it is about a
    degree; with the head under the hand it is over twice that and the attached surface (seeded, so its
    own points would make the posterior look sure) learns nothing more."""
    rng = np.random.default_rng(5)
    sc = TestScene()
    poses = sc.sweep(12, rng, length_m=0.02)
    cfg = ICGConfig(
        motion_filter=True,
        min_support_fraction=0.08,
        occlusion_m=0.01,
        attached=True,
        attached_learn_sigma_rot=np.radians(2.0),
    )
    tr = ICGTracker(probe_vm, sc.K, cfg)
    f0 = sc.render(poses[0], rng)
    tr.reset(f0.T_C_P, f0.color, f0.depth)
    f1 = sc.render(poses[1], rng)
    r = tr.track(f1.color, f1.depth)
    r_clear = r.probe_rotation_sigma
    assert r.valid and np.degrees(r_clear) < 1.5
    assert tr.attached is not None
    before = tr.attached.weight.copy()
    sigmas = []
    for T in poses[2:]:
        f, vis = cover_probe(sc.render(T, rng), sc.K, 0.6, start=0.4, rim=1)
        r = tr.track(f.color, f.depth)
        assert r.valid
        sigmas.append(r.probe_rotation_sigma)
    assert min(sigmas) > max(cfg.attached_learn_sigma_rot, 2.0 * r_clear)
    # no learning frame: the weights only decay on learning frames, so nothing has changed but the carving
    assert np.all(tr.attached.weight <= before + 1e-9)


def test_a_reset_forgets_what_the_previous_track_learnt(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """A reset starts a new track: the surface learnt along the old one (which a divergence says was wrong)
    is dropped, and only the reset frame's hand is attached."""
    rng = np.random.default_rng(5)
    sc = TestScene()
    f = sc.render(sc.probe_pose_W(0.0, 0.0, np.array([0.0, 0.15, 0.0])), rng)
    cfg = ICGConfig(motion_filter=True, min_support_fraction=0.08, occlusion_m=0.01, attached=True)
    tr = ICGTracker(probe_vm, sc.K, cfg)
    wrong = make_T(so3_exp(np.array([0.0, 0.0, np.radians(40.0)])), np.array([0.02, 0.0, 0.0]))
    tr.reset(f.T_C_P @ wrong, f.color, f.depth)  # a wrong track learns the scene in the wrong place
    assert tr.attached is not None
    p_wrong = tr.attached.points()[0]
    hand_c = 0.5 * (sc.hand.vertices.min(axis=0) + sc.hand.vertices.max(axis=0))
    hand_s = sc.hand.vertices.max(axis=0) - sc.hand.vertices.min(axis=0)
    assert np.percentile(_box_distance(p_wrong, hand_c, hand_s), 95) > 0.005
    tr.reset(f.T_C_P, f.color, f.depth)
    p = tr.attached.points()[0]
    assert len(p) > 50
    assert np.percentile(_box_distance(p, hand_c, hand_s), 95) < 0.003
    tr.reset(f.T_C_P, f.color)  # without depth: nothing learnt at all
    assert len(tr.attached.points()[0]) == 0


def _noisy_plane(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plane 0.6 m away turned 40 deg about y, as the sensor gives it (1.3 mm noise, 1 mm steps):
    intrinsics (3, 3), depth (240, 320) metres and the plane's unit normal (3,), facing the camera."""
    from mlrecon.sim.camera import astra2_intrinsics

    K = astra2_intrinsics(320, 240)
    normal = np.array([np.sin(np.radians(40.0)), 0.0, -np.cos(np.radians(40.0))])
    v, u = np.mgrid[0:240, 0:320].astype(float)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    z = (normal @ np.array([0.0, 0.0, 0.6])) / (rays @ normal)
    depth = np.round((z + rng.normal(0.0, 0.0013, z.shape)) / 0.001) * 0.001
    return K, depth.astype(np.float32), normal


def test_measured_normals_of_a_noisy_plane_are_within_a_few_degrees() -> None:
    """The normals the hand is learnt with come from smoothed depth: on the sensor's noise, differences of
    the raw depth one pixel apart are about 20 deg off the plane's normal (median)."""
    K, depth, normal = _noisy_plane(np.random.default_rng(0))
    pts = np.random.default_rng(1).uniform(-0.02, 0.02, (500, 3))
    T = make_T(np.eye(3), np.array([0.0, 0.0, 0.6]))
    errors = {}
    for box, step in ((1, 1), (3, 2)):
        surf = AttachedSurface(pts, AttachedConfig(normal_box_px=box, normal_step_px=step))
        p, n = surf._measured_points(T, depth, K, 1)
        assert len(p) > 1000
        errors[box] = np.degrees(np.arccos(np.clip(n @ normal, -1.0, 1.0)))
    assert np.median(errors[3]) < 6.0 and np.percentile(errors[3], 90) < 10.0
    assert np.median(errors[1]) > 2.5 * np.median(errors[3])  # what the raw differences gave


def test_a_voxel_keeps_the_mean_of_its_pixels() -> None:
    """A frame's vote for a voxel is the mean of all its pixels, not one of them: on a plane whose pixels
    are alternately 1 mm in front of it and 1 mm behind it, the learnt points lie on the plane."""
    from mlrecon.sim.camera import astra2_intrinsics

    K = astra2_intrinsics(640, 480)
    v, u = np.mgrid[0:480, 0:640]
    depth = (0.6 + np.where((u + v) % 2 == 0, 0.001, -0.001)).astype(np.float32)
    # model points 1 cm behind the plane: the plane is within the learnt band around the model
    model = np.array([[0.0, 0.0, 0.61]]) + np.random.default_rng(3).uniform(-0.003, 0.003, (200, 3))
    surf = AttachedSurface(model, AttachedConfig(face_clearance_m=-1.0, margin_m=0.03, normal_box_px=3))
    surf.update(np.eye(4), depth, K, 0.0, votes=16.0, stride=1)
    p, n, _w = surf.points()
    assert len(p) > 20
    assert np.median(np.abs(p[:, 2] - 0.6)) < 0.0003  # each pixel is 1 mm off
    assert np.min(-n[:, 2]) > np.cos(np.radians(5.0))


def test_a_hand_learnt_at_a_wrong_start_is_forgotten_when_the_probe_disagrees(probe_vm) -> None:  # type: ignore[no-untyped-def]
    """A re-initialisation 8 deg off about the probe axis seeds the hand there, and the hand then holds
    the pose where it was learnt; where the probe's own evidence keeps pointing elsewhere frame after
    frame (``attached_conflict_sigmas``), the hand is forgotten and the track comes back to the probe."""
    rng = np.random.default_rng(6)
    sc = TestScene()
    poses = sc.sweep(45, rng, length_m=0.04)
    wrong = make_T(so3_exp(np.array([0.0, 0.0, np.radians(8.0)])), np.zeros(3))
    final = {}
    for sigmas in (0.0, 2.0):
        cfg = ICGConfig(
            motion_filter=True,
            min_support_fraction=0.08,
            occlusion_m=0.01,
            attached=True,
            attached_conflict_sigmas=sigmas,
        )
        tr = ICGTracker(probe_vm, sc.K, cfg)
        f0 = sc.render(poses[0], rng)
        tr.reset(f0.T_C_P @ wrong, f0.color, f0.depth)
        err = []
        for T in poses[1:]:
            f = sc.render(T, rng)
            r = tr.track(f.color, f.depth)
            assert r.valid
            err.append(float(np.degrees(rotation_angle(r.T[:3, :3].T @ f.T_C_P[:3, :3]))))
        final[sigmas] = float(np.mean(err[-10:]))
        assert (tr.attached_conflicts > 0) == (sigmas > 0)
    assert final[2.0] < 1.5
    assert final[0.0] > 2.0 * final[2.0]
