"""Reconstruction metrics (mlrecon.eval.volume) on synthetic volumes with known answers."""

from __future__ import annotations

import numpy as np

from mlrecon.eval.volume import evaluate, otsu_threshold, resample_labels, surface_distances
from mlrecon.geometry.transforms import make_T, so3_exp
from mlrecon.runtime.messages import Volume


def _phantom(shift_vox: float = 0.0, n: int = 48):
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(float)
    labels = np.ones((n, n, n), np.uint8)
    labels[(x - 24) ** 2 + (y - 24) ** 2 + (z - 20) ** 2 <= 8**2] = 2  # lesion
    labels[((x - 10) ** 2 + (z - 36) ** 2 <= 3**2)] = 3  # vessel along y
    rng = np.random.default_rng(0)
    lx = x - shift_vox
    est = np.where((lx - 24) ** 2 + (y - 24) ** 2 + (z - 20) ** 2 <= 8**2, 40.0, 140.0)
    est[((lx - 10) ** 2 + (z - 36) ** 2 <= 3**2)] = 5.0
    vals = np.clip(est + rng.normal(0, 8, est.shape), 1, 255).astype(np.uint8)
    spacing = np.full(3, 0.0005)
    return Volume(vals, spacing, np.zeros(3)), labels


def test_perfect_reconstruction_scores_high() -> None:
    vol, labels = _phantom()
    m = {s.name: s for s in evaluate(vol, labels, sigma_vox=1.0)}
    assert set(m) == {"lesion", "vessel"}
    assert m["lesion"].dice > 0.93 and m["vessel"].dice > 0.85
    assert m["lesion"].asd_mm < 0.3
    assert abs(m["lesion"].size_error_mm[0]) <= 1.0
    np.testing.assert_allclose(m["lesion"].size_true_mm, 8.5, atol=0.6)  # 17 voxels of 0.5 mm


def test_shift_lowers_dice_and_raises_distances() -> None:
    vol, labels = _phantom(shift_vox=4.0)
    m = {s.name: s for s in evaluate(vol, labels, sigma_vox=1.0)}
    assert m["lesion"].dice < 0.85
    assert m["lesion"].asd_mm > 0.7
    assert m["lesion"].hausdorff_mm >= 1.9  # 4 voxels = 2 mm


def test_surface_distance_of_shifted_cube() -> None:
    a = np.zeros((20, 20, 20), bool)
    a[5:15, 5:15, 5:15] = True
    b = np.roll(a, 2, axis=2)
    d = surface_distances(a, b, np.array([1.0, 1.0, 1.0]))
    assert d.max() == 2.0


def test_otsu_separates_two_modes() -> None:
    v = np.r_[np.full(500, 30.0), np.full(500, 200.0)]
    t = otsu_threshold(v)
    assert 30 < t < 200


def test_resample_labels_through_pose() -> None:
    labels = Volume(np.zeros((10, 12, 14), np.uint8), np.full(3, 0.001), np.array([0.01, 0.02, 0.03]))
    labels.data[5, 6, 7] = 2
    T = make_T(so3_exp(np.array([0.0, 0.0, np.pi / 2])), np.array([0.1, 0.0, 0.0]))
    p_lab = labels.origin + np.array([7, 6, 5]) * 0.001
    p_cam = T[:3, :3] @ p_lab + T[:3, 3]
    target = Volume(np.zeros((5, 5, 5), np.uint8), np.full(3, 0.001), p_cam - 0.002)
    out = resample_labels(labels, target, T)
    assert out[2, 2, 2] == 2 and out.sum() == 2


def test_reference_mode_compares_two_reconstructions() -> None:
    vol, labels = _phantom()
    same = {s.name: s for s in evaluate(vol, labels, reference=vol.data, sigma_vox=1.0)}
    assert same["lesion"].dice == 1.0 and same["lesion"].asd_mm == 0.0
    shifted, _ = _phantom(shift_vox=3.0)
    m = {s.name: s for s in evaluate(shifted, labels, reference=vol.data, sigma_vox=1.0)}
    assert m["lesion"].dice < 0.9 and m["lesion"].hausdorff_mm >= 1.4


def _deep_lesion(n: int = 48):
    """A hypoechoic lesion whose bottom lies 1 voxel above the end of the covered region (the bottom of the
    frames): below it the volume is 0, as a compounded volume is outside the swept region."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(float)
    labels = np.ones((n, n, n), np.uint8)
    inside = (x - 24) ** 2 + (y - 24) ** 2 + (z - 30) ** 2 <= 7**2
    labels[inside] = 2
    rng = np.random.default_rng(1)
    vals = np.where(inside, 55.0, 110.0) + rng.normal(0, 10, inside.shape)
    covered = z <= 38  # the lesion ends at z = 37
    vals = np.where(covered, np.clip(vals, 1, 255), 0).astype(np.uint8)
    labels[~covered] = 0
    return Volume(vals, np.full(3, 0.0005), np.zeros(3)), labels


def test_masked_smooth_keeps_level_at_the_edge_of_coverage() -> None:
    from mlrecon.eval.volume import masked_smooth

    v = np.zeros((20, 20, 20))
    v[:12] = 100.0
    s = masked_smooth(v, v > 0, 2.0)
    np.testing.assert_allclose(s[:12], 100.0)
    assert np.all(s[12:] == 0)
    # a plain Gaussian darkens the last covered slices by up to half
    from scipy import ndimage

    assert ndimage.gaussian_filter(v, 2.0)[11].mean() < 70


def test_segmentation_does_not_leak_into_the_uncovered_band() -> None:
    from scipy import ndimage

    from mlrecon.eval.volume import segment_component

    vol, labels = _deep_lesion()
    (m,) = evaluate(vol, labels, sigma_vox=2.0)
    assert m.name == "lesion" and m.dice > 0.9 and m.asd_mm < 0.35
    assert m.voxels_est < 1.2 * m.voxels_true
    # the same rule on a plain Gaussian leaks along the edge of the covered region (the old defect)
    data = vol.data > 0
    plain = ndimage.gaussian_filter(vol.data.astype(float), 2.0)
    t = labels == 2
    leak = segment_component(plain, t, labels == 1, data, tissue_level=float(np.median(plain[labels == 1])))
    assert leak.sum() > 1.6 * t.sum()  # measured: about twice the lesion


def test_rigid_registration_recovers_a_shift() -> None:
    from scipy import ndimage

    from mlrecon.eval.volume import register_rigid

    rng = np.random.default_rng(3)
    tex = ndimage.gaussian_filter(rng.normal(size=(40, 44, 48)), 2.0)
    data = np.clip(120 + 600 * tex, 1, 255).astype(np.uint8)
    fixed = Volume(data, np.full(3, 0.0005), np.zeros(3))
    moving = Volume(data, np.full(3, 0.0005), np.array([0.0015, -0.0005, 0.0]))  # content moved 1.5 mm
    T = register_rigid(moving, fixed, n_samples=8000)
    np.testing.assert_allclose(T[:3, 3], [-0.0015, 0.0005, 0.0], atol=2e-4)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=0.01)
    same = register_rigid(fixed, fixed, n_samples=8000)
    np.testing.assert_allclose(same, np.eye(4), atol=1e-3)


def test_eval_volume_cli_registers_onto_the_reference(tmp_path, capsys) -> None:
    import argparse
    import json

    from mlrecon.cli import eval_volume
    from mlrecon.io.volume_io import write_volume

    vol, labels = _phantom()
    shifted = Volume(vol.data, vol.spacing, vol.origin + np.array([0.0015, 0.0, 0.0]))  # 3 voxels off
    write_volume(tmp_path / "ref.nrrd", vol)
    write_volume(tmp_path / "est.nrrd", shifted)
    write_volume(tmp_path / "labels.nrrd", Volume(labels, vol.spacing, shifted.origin))
    res = {}
    for reg in (False, True):
        p = argparse.ArgumentParser()
        eval_volume.add_arguments(p)
        argv = ["--volume", str(tmp_path / "est.nrrd"), "--truth", str(tmp_path / "labels.nrrd")]
        argv += ["--same-frame", "--reference", str(tmp_path / "ref.nrrd"), "--json", "--sigma", "1"]
        assert eval_volume.run(p.parse_args(argv + (["--register"] if reg else []))) == 0
        res[reg] = json.loads(capsys.readouterr().out)["structures"]
    lesion = {r: next(s for s in res[r] if s["name"] == "lesion") for r in res}
    assert lesion[False]["dice"] < 0.85
    assert lesion[True]["dice"] > 0.95 and lesion[True]["asd_mm"] < 0.2
