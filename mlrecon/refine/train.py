"""Training loop and ONNX export of the Pose Refiner (torch; training time only).

Deterministic: given the seed, data generation (numpy), weight initialisation and batch order (torch and
numpy generators seeded from it), single-threaded deterministic torch kernels; so
``mlrecon train-refiner --seed N`` reproduces the shipped weights on the same torch build.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mlrecon.refine.dataset import WindowSampler, make_scan
from mlrecon.refine.losses import WEIGHTS, refiner_loss
from mlrecon.refine.network import PoseRefinerNet, RefinerConfig
from mlrecon.refine.noise import TrackerErrorModel, fitted_error_model

ONNX_INPUT = "poses_normalised"
ONNX_OUTPUTS = ("stage1", "stage2")
OPSET = 17
NOISE_MODELS = ("hand", "fitted")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (the paper's optimiser; data and epochs sized for a shared 2-core CPU).

    Attributes
    ----------
    seed : int
        Seeds data generation, initialisation and batch order.
    epochs : int
        Passes; one epoch draws one random window from every training scan.
    n_scans : int
        Number of simulated training scans (the paper: 243).
    window : int
        Training window length, frames.
    batch : int
        Batch size (the paper: 32).
    lr : float
        AdamW learning rate (the paper: 1e-3), cosine-annealed to zero over all steps.
    weight_decay : float
        AdamW weight decay.
    channels1, channels2, kernel : int
        Network size (see :class:`mlrecon.refine.network.RefinerConfig`).
    noise_model : {"hand", "fitted"}
        Error model of the training inputs: the hand-set :class:`TrackerErrorModel` () (the shipped
        weights) or the model fitted to our tracker (:func:`mlrecon.refine.noise.fitted_error_model`).
    spike_rate_hz : float or None
        Spike rate of the training inputs, per second; None: ``spike_boost`` times the noise model's own
        rate. The default 0.3 is 2.5 times the hand-set model's 0.12 (the benchmark keeps the model's rate).
    spike_boost : float
        Augmentation factor where ``spike_rate_hz`` is None: more spikes than the tracker shows give the
        network more to learn to reject.
    """

    seed: int = 0
    epochs: int = 300
    n_scans: int = 243
    window: int = 256
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-2
    channels1: int = 48
    channels2: int = 48
    kernel: int = 3
    noise_model: str = "hand"
    spike_rate_hz: float | None = 0.3
    spike_boost: float = 2.5

    def network(self) -> RefinerConfig:
        return RefinerConfig(self.channels1, self.channels2, self.kernel)

    def error_model(self) -> TrackerErrorModel:
        """The error model of the training inputs: :attr:`noise_model` with this config's spike rate."""
        if self.noise_model not in NOISE_MODELS:
            raise ValueError(f"noise_model {self.noise_model!r}: expected one of {', '.join(NOISE_MODELS)}")
        base = fitted_error_model() if self.noise_model == "fitted" else TrackerErrorModel()
        rate = self.spike_boost * base.spike_rate_hz if self.spike_rate_hz is None else self.spike_rate_hz
        return dataclasses.replace(base, spike_rate_hz=rate)


def _deterministic(seed: int) -> None:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)


def train(
    cfg: TrainConfig,
    log: Callable[[str], None] = print,
    error_model: TrackerErrorModel | None = None,
) -> tuple[PoseRefinerNet, dict[str, Any]]:
    """Train a :class:`PoseRefinerNet` on simulated scans.

    Returns
    -------
    model : PoseRefinerNet
        In eval mode.
    history : dict
        ``{"loss": [per-epoch mean], "frames": total training frames, "seconds": wall time, ...}``.
    """
    _deterministic(cfg.seed)
    error_model = error_model or cfg.error_model()
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    scans = [make_scan(rng, model=error_model) for _ in range(cfg.n_scans)]
    sampler = WindowSampler(scans, cfg.window)
    n_frames = int(sum(len(s.t) for s in scans))
    log(f"data: {len(scans)} scans, {n_frames} frames, {time.perf_counter() - t0:.1f} s")
    model = PoseRefinerNet(cfg.network())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(sampler) / cfg.batch)
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total)
    history: dict[str, Any] = {"loss": [], "frames": n_frames, "scans": len(scans), "steps": total}
    model.train()
    for epoch in range(cfg.epochs):
        order = rng.permutation(len(sampler))
        losses = []
        for k in range(steps_per_epoch):
            ids = order[k * cfg.batch : (k + 1) * cfg.batch]
            x, y = sampler.batch(rng, ids)
            xt, yt = torch.from_numpy(x), torch.from_numpy(y)
            x1, xs = model(xt)
            loss, _ = refiner_loss(x1, xs, yt)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
        history["loss"].append(float(np.mean(losses)))
        if epoch % 5 == 0 or epoch == cfg.epochs - 1:
            log(
                f"epoch {epoch + 1}/{cfg.epochs} loss {history['loss'][-1]:.5f} "
                f"({time.perf_counter() - t0:.0f} s)"
            )
    history["seconds"] = time.perf_counter() - t0
    model.eval()
    return model, history


def export_onnx(model: PoseRefinerNet, path: Path) -> None:
    """Write ``model`` as ONNX: input (1, 9, L) normalised poses, outputs stage1 and stage2 (1, 9, L)."""
    model.eval()
    example = torch.zeros(1, 9, 64)
    torch.onnx.export(
        model,
        (example,),
        str(path),
        input_names=[ONNX_INPUT],
        output_names=list(ONNX_OUTPUTS),
        dynamic_axes={
            ONNX_INPUT: {2: "frames"},
            ONNX_OUTPUTS[0]: {2: "frames"},
            ONNX_OUTPUTS[1]: {2: "frames"},
        },
        opset_version=OPSET,
        dynamo=False,
    )


def write_metadata(
    path: Path, cfg: TrainConfig, history: dict[str, Any], error_model: TrackerErrorModel
) -> None:
    """The JSON beside the ONNX file: training config, seed, loss weights, error model, history."""
    meta = {
        "train_config": dataclasses.asdict(cfg),
        "loss_weights": WEIGHTS,
        "error_model": error_model.to_dict(),
        "receptive_fields_frames": list(cfg.network().receptive_fields()),
        "s_p_m": 0.1,
        "torch": torch.__version__,
        "history": history,
    }
    path.write_text(json.dumps(meta, indent=1))
