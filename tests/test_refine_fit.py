"""Fitting the tracker error model: parameters drawn from a known model come back; the stored fit loads."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mlrecon.geometry.transforms import so3_exp
from mlrecon.refine.fit import Residuals, fit_error_model, residuals
from mlrecon.refine.noise import FIT_FILE, TrackerErrorModel, corrupt, fitted_error_model, sample_errors
from mlrecon.refine.trajectories import make_clean_trajectory

KNOWN = TrackerErrorModel(
    jitter_m=(0.3e-3, 0.5e-3, 1.2e-3),
    jitter_rot_rad=(0.004, 0.006, 0.015),
    jitter_ar=(0.4, 0.4),
    jitter_ar_rot=(0.6, 0.6),
    bias_m=(0.5e-3, 0.7e-3, 1.5e-3),
    bias_rot_rad=(0.003, 0.004, 0.01),
    bias_tau_s=(3.0, 3.0),
    offset_rot_rad=(0.0, 0.0, 0.02),
    spike_rate_hz=0.1,
    spike_frames=(2, 5),
    spike_m=(0.006, 0.02),
    spike_rad=(0.02, 0.05),
    gap_rate_hz=0.05,
    gap_frames=(5, 20),
    spread=0.1,
)


@pytest.fixture(scope="module")
def fitted() -> tuple[TrackerErrorModel, dict]:
    rng = np.random.default_rng(0)
    scans = []
    for _ in range(12):
        dp, dw, v = sample_errors(1800, 1 / 30, rng, KNOWN)
        scans.append(Residuals(np.arange(1800) / 30, dp, dw, v))
    return fit_error_model(scans)


def test_fit_recovers_jitter_bias_and_offset_per_axis(fitted) -> None:  # type: ignore[no-untyped-def]
    m, _ = fitted
    np.testing.assert_allclose(m.jitter_m, KNOWN.jitter_m, rtol=0.15)
    np.testing.assert_allclose(m.jitter_rot_rad, KNOWN.jitter_rot_rad, rtol=0.15)
    np.testing.assert_allclose(m.bias_m, KNOWN.bias_m, rtol=0.3)
    np.testing.assert_allclose(m.bias_rot_rad, KNOWN.bias_rot_rad, rtol=0.3)
    assert 0.25 <= m.jitter_ar[0] <= m.jitter_ar[1] <= 0.55
    assert 0.45 <= m.jitter_ar_rot[0] <= m.jitter_ar_rot[1] <= 0.75
    assert 1.5 <= m.bias_tau_s[0] <= m.bias_tau_s[1] <= 6.0
    # the constant twist about the probe's long axis is found, the other offsets are near zero
    assert abs(m.offset_rot_rad[2] - 0.02) < 0.004
    assert max(abs(m.offset_rot_rad[0]), abs(m.offset_rot_rad[1])) < 0.004
    assert max(abs(o) for o in m.offset_m) < 0.5e-3
    assert 0.03 <= m.spread <= 0.3


def test_fit_recovers_spikes_and_missing_spans(fitted) -> None:  # type: ignore[no-untyped-def]
    m, rep = fitted
    assert m.spike_rate_hz == pytest.approx(0.1, rel=0.35)
    assert m.gap_rate_hz == pytest.approx(0.05, rel=0.35)
    assert m.gap_frames[0] == 5 and 17 <= m.gap_frames[1] <= 24  # overlapping spans merge now and then
    assert 1 <= m.spike_frames[0] <= 2 and 4 <= m.spike_frames[1] <= 5
    assert 0.004 < m.spike_m[0] < m.spike_m[1] < 0.024
    assert 0.01 < m.spike_rad[0] < m.spike_rad[1] < 0.06
    assert m.spike_axes[2] > 1.3 * min(m.spike_axes[:2])  # spikes are twice as likely along z
    assert rep["gross_pct"] == 0.0


def test_gross_errors_are_counted_and_left_out() -> None:
    rng = np.random.default_rng(1)
    dp, dw, v = sample_errors(1800, 1 / 30, rng, KNOWN, gaps=False)
    clean = fit_error_model([Residuals(np.arange(1800) / 30, dp, dw, v)])[0]
    dw2 = dw.copy()
    dw2[600:700, 2] += np.pi * 0.9  # a turned twin for 100 frames
    m, rep = fit_error_model([Residuals(np.arange(1800) / 30, dp, dw2, v)])
    assert rep["gross_pct"] == pytest.approx(100 * 100 / 1800, abs=0.1)
    assert m.jitter_rot_rad[2] == pytest.approx(clean.jitter_rot_rad[2], rel=0.2)


def test_residuals_invert_corrupt() -> None:
    rng = np.random.default_rng(2)
    t, T = make_clean_trajectory("free", 10.0, 30.0, rng)
    dp, dw, v = sample_errors(len(t), 1 / 30, np.random.default_rng(3), KNOWN)
    N = T.copy()
    N[:, :3, 3] += dp
    N[:, :3, :3] = T[:, :3, :3] @ so3_exp(dw)
    r = residuals(t, N, v, T)
    np.testing.assert_allclose(r.dp, dp, atol=1e-12)
    np.testing.assert_allclose(r.dw, dw, atol=1e-9)
    # corrupt() draws the same errors from the same generator state
    N2, v2 = corrupt(t, T, np.random.default_rng(3), KNOWN)
    np.testing.assert_allclose(N2, N, atol=1e-12)
    assert np.array_equal(v2, v)


def test_bad_fit_input_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="valid frames"):
        fit_error_model(
            [Residuals(np.arange(10) / 30, np.zeros((10, 3)), np.zeros((10, 3)), np.ones(10, bool))]
        )
    with pytest.raises(ValueError, match="unknown tracker error model parameters: nope"):
        TrackerErrorModel.from_dict({"nope": 1.0})


def test_stored_fit_loads_and_round_trips(tmp_path) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "fit.json"
    p.write_text(json.dumps({"model": KNOWN.to_dict()}))
    assert fitted_error_model(p) == KNOWN
    assert fitted_error_model(tmp_path / "absent.json") == TrackerErrorModel()
    if FIT_FILE.is_file():
        doc = json.loads(FIT_FILE.read_text())
        assert {"model", "report", "recordings", "commit"} <= set(doc)
        m = fitted_error_model()
        assert m.offset_m == (0.0, 0.0, 0.0) and m.offset_rot_rad == (0.0, 0.0, 0.0)  # training model
        assert all(s > 0 for s in (*m.jitter_m, *m.jitter_rot_rad))
