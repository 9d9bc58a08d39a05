"""The Pose Refiner network: receptive fields, loss terms, ONNX export and deterministic training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mlrecon.refine import losses  # noqa: E402
from mlrecon.refine.inference import OnnxRefiner  # noqa: E402
from mlrecon.refine.network import STAGE1_DILATIONS, STAGE2_DILATIONS, PoseRefinerNet, RefinerConfig  # noqa: E402
from mlrecon.refine.train import TrainConfig, export_onnx, train  # noqa: E402


def _net(kernel: int = 3, channels: int = 8, seed: int = 0) -> PoseRefinerNet:
    torch.manual_seed(seed)
    net = PoseRefinerNet(RefinerConfig(channels, channels, kernel))
    with torch.no_grad():  # the heads start at zero (identity); give them weights so every path shows
        for head in (net.head1, net.head2):
            head.weight.normal_(0, 0.5)
    return net.eval()


def _changed(net: PoseRefinerNet, length: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Which output frames of (stage 1, stage 2) depend on input frame j.

    Forward-mode derivatives along a perturbation of frame j, in float64: outside the receptive field they
    are exactly zero, inside they are non-zero (a finite perturbation would be lost in rounding at the far
    edge, where the path runs through every layer's outermost tap).
    """
    net = net.double()
    x = torch.randn(1, 9, length, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    v = torch.zeros_like(x)
    v[0, :, j] = 1.0
    _, (d1, d2) = torch.func.jvp(net, (x,), (v,))
    return (d1 != 0).any(1)[0].numpy(), (d2 != 0).any(1)[0].numpy()


@pytest.mark.parametrize("kernel", [3, 5])
def test_receptive_fields_match_the_dilations(kernel: int) -> None:
    net = _net(kernel)
    r1, r12 = net.config.receptive_fields()
    assert r1 == 3 + (kernel - 1) * sum(STAGE1_DILATIONS)  # dilations 1..16, increments +-1
    assert r12 == r1 + 2 + (kernel - 1) * sum(STAGE2_DILATIONS)  # plus dilations 1..128
    h1, h12 = r1 // 2, r12 // 2
    length = 2 * h12 + 201
    j = length // 2
    c1, c2 = _changed(net, length, j)
    idx = np.arange(length)
    np.testing.assert_array_equal(c1, np.abs(idx - j) <= h1)  # stage 1: exactly its receptive field
    np.testing.assert_array_equal(c2, np.abs(idx - j) <= h12)  # stage 1+2: exactly the combined field


def test_stage2_sees_the_whole_training_window() -> None:
    net = _net()
    window = TrainConfig().window
    assert net.config.receptive_fields()[1] > window
    for j in (0, window // 2, window - 1):
        c1, c2 = _changed(net, window, j)
        assert c2.all()  # every output of the window depends on every input frame
        assert not c1.all()  # stage 1 alone is local


def test_untrained_network_is_the_identity() -> None:
    net = PoseRefinerNet(RefinerConfig(8, 8, 3)).eval()
    x = torch.randn(2, 9, 50)
    with torch.no_grad():
        x1, xs = net(x)
    torch.testing.assert_close(x1, x, rtol=0, atol=0)
    torch.testing.assert_close(xs, x, rtol=0, atol=0)


def test_constant_sequence_passes_unchanged_through_any_weights() -> None:
    net = _net(channels=16)  # random weights everywhere, heads included
    x = torch.randn(2, 9, 1).expand(2, 9, 80).contiguous()
    with torch.no_grad():
        x1, xs = net(x)
    torch.testing.assert_close(x1, x, rtol=0, atol=0)
    torch.testing.assert_close(xs, x, rtol=0, atol=0)


def _pose_batch(seed: int) -> torch.Tensor:
    from mlrecon.refine.dataset import WindowSampler, make_scan

    rng = np.random.default_rng(seed)
    x, y = WindowSampler([make_scan(rng, seconds=8.0)], 64).batch(rng, np.array([0, 0]))
    return torch.from_numpy(x).double(), torch.from_numpy(y).double()


@pytest.mark.parametrize("name", ["geodesic", "l1", "velocity", "fft"])
def test_each_loss_term_is_zero_on_identical_and_positive_otherwise(name: str) -> None:
    x, y = _pose_batch(0)
    fn = {
        "geodesic": losses.geodesic,
        "l1": losses.l1,
        "velocity": losses.velocity,
        "fft": losses.fft_magnitude,
    }[name]
    assert float(fn(y, y)) == pytest.approx(0.0, abs=1e-7)
    assert float(fn(x, y)) > 1e-5
    # Gradients exist and are finite at and away from the optimum.
    xr = x.clone().requires_grad_(True)
    fn(xr, y).backward()
    assert torch.isfinite(xr.grad).all()
    yr = y.clone().requires_grad_(True)
    fn(yr, y).backward()
    assert torch.isfinite(yr.grad).all()


def test_geodesic_term_is_the_rotation_angle() -> None:
    from mlrecon.geometry.transforms import rot6d_from_matrix, so3_exp

    angles = np.array([0.01, 0.3, 1.0, 2.5])
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R0 = so3_exp(np.array([0.2, -0.1, 0.4]))
    a = torch.zeros(1, 9, 4, dtype=torch.float64)
    b = torch.zeros(1, 9, 4, dtype=torch.float64)
    for i, ang in enumerate(angles):
        a[0, :6, i] = torch.from_numpy(rot6d_from_matrix(R0))
        b[0, :6, i] = torch.from_numpy(rot6d_from_matrix(R0 @ so3_exp(axis * ang)))
    assert float(losses.geodesic(a, b)) == pytest.approx(angles.mean(), rel=1e-6)


def test_total_loss_uses_the_papers_weights_on_both_outputs() -> None:
    assert losses.WEIGHTS == {"geodesic": 1.0, "l1": 5.0, "velocity": 3.0, "fft": 0.1}
    x, y = _pose_batch(1)
    total, parts = losses.refiner_loss(x, y, y)
    assert all(v == pytest.approx(0.0, abs=1e-6) for k, v in parts.items() if k.startswith("s2"))
    assert float(total) == pytest.approx(sum(parts.values()), rel=1e-9)
    assert parts["s1_l1"] == pytest.approx(5.0 * float(losses.l1(x, y)), rel=1e-9)


def test_onnx_export_matches_torch(tmp_path: Path) -> None:
    net = _net(channels=16)
    path = tmp_path / "net.onnx"
    export_onnx(net, path)
    runner = OnnxRefiner(path)
    for length in (40, 700):
        x = torch.randn(1, 9, length, generator=torch.Generator().manual_seed(length)) * 0.5
        with torch.no_grad():
            t1, t2 = net(x)
        o1, o2 = runner.run_normalised(x[0].numpy())
        np.testing.assert_allclose(o1, t1[0].numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(o2, t2[0].numpy(), atol=1e-5, rtol=0)


def test_training_is_deterministic() -> None:
    cfg = TrainConfig(seed=3, epochs=3, n_scans=8, window=64, batch=4, channels1=8, channels2=8)
    m1, h1 = train(cfg, log=lambda _: None)
    m2, h2 = train(cfg, log=lambda _: None)
    assert h1["loss"] == h2["loss"]
    for p1, p2 in zip(m1.parameters(), m2.parameters(), strict=True):
        torch.testing.assert_close(p1, p2, rtol=0, atol=0)
    _, h3 = train(TrainConfig(**{**cfg.__dict__, "seed": 4}), log=lambda _: None)
    assert h3["loss"] != h1["loss"]


def test_training_learns_to_beat_the_identity_on_held_out_windows() -> None:
    from mlrecon.refine.dataset import WindowSampler, make_scan

    cfg = TrainConfig(seed=3, epochs=40, n_scans=8, window=64, batch=4, lr=2e-3, channels1=16, channels2=16)
    model, _ = train(cfg, log=lambda _: None)
    rng = np.random.default_rng(99)
    x, y = WindowSampler([make_scan(rng, seconds=8.0) for _ in range(4)], 64).batch(rng, np.arange(4))
    xt, yt = torch.from_numpy(x).double(), torch.from_numpy(y).double()
    with torch.no_grad():
        before, _ = losses.refiner_loss(xt, xt, yt)  # the identity (an untrained network)
        after, _ = losses.refiner_loss(*model.double()(xt), yt)
    assert float(after) < 0.95 * float(before)
