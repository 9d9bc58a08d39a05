"""The dual-stage Pose Refiner network (paper section 2), in torch. Training and export only.

Input and outputs are normalised pose sequences (B, 9, L) (see :mod:`mlrecon.refine.encoding`):

- stage 1, E1: a dilated temporal CNN with dilations 1, 2, 4, 8, 16 predicts the high-frequency jitter
  n_hf; X1 = X~ - n_hf;
- fusion: concat(X~, X1, stage-1 features) along channels (X~ and X1 through the increment layer below);
- stage 2, E2: a dilated temporal CNN with dilations 1, 2, ..., 128 predicts the low-frequency bias n_lf;
  the normalised refined sequence is X1 - n_lf (denormalised outside: X* = Lambda (X1 - n_lf) + x_ref).

Convolutions are non-causal (offline), centred, with replicate padding so the output length equals the input
length. Each block is ``x + W1x1(GELU(conv_k,d(x)))``: one dilated convolution per dilation.

The encoders look at the sequences through a fixed increment layer: the backward and forward frame-to-frame
differences ``[x_t - x_{t-1}, x_{t+1} - x_t]`` times a gain :data:`INCREMENT_GAIN`, and the predicted
corrections are divided by the same gain. The normalised poses are O(1) while the errors to remove are O(0.01)
(a millimetre in units of s_p = 0.1 m); features built on the raw sequence would have to cancel the O(1)
motion to a part in a thousand, which AdamW at lr 1e-3 cannot resolve in a CPU-sized training run. The
increments carry the same information up to the constant offset, which no filter can observe anyway, and the
residual paths ``X1 = X~ - n_hf`` and ``X1 - n_lf`` stay exactly the paper's.

With kernel size k, stage 1 sees ``3 + (k-1) * 31`` frames (65 for k = 3: the increments add one frame each
side) and stage 2 adds ``2 + (k-1) * 255`` (512), a total receptive field of 577 frames (19 s at 30 Hz), more
than twice the training window, so in training every output frame depends on every input frame. No
normalisation layer mixes time, so the receptive fields are exact. The output heads start at zero: an
untrained network is the identity. No layer has a bias and GELU(0) = 0, so zero increments give zero
corrections: a constant pose sequence comes out exactly unchanged, trained or not.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

STAGE1_DILATIONS: tuple[int, ...] = (1, 2, 4, 8, 16)
STAGE2_DILATIONS: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128)
INCREMENT_GAIN: float = 30.0
"""Scale of the increment layer: frame-to-frame increments of about 0.03 normalised units become O(1)."""


@dataclasses.dataclass(frozen=True)
class RefinerConfig:
    """Network size.

    Attributes
    ----------
    channels1, channels2 : int
        Feature channels of stage 1 and stage 2.
    kernel : int
        Temporal kernel size (odd).
    """

    channels1: int = 48
    channels2: int = 48
    kernel: int = 3

    def receptive_fields(self) -> tuple[int, int]:
        """(stage 1, stage 1 + 2) receptive fields in frames."""
        r1 = 3 + (self.kernel - 1) * sum(STAGE1_DILATIONS)
        return r1, r1 + 2 + (self.kernel - 1) * sum(STAGE2_DILATIONS)


def increments(x: torch.Tensor) -> torch.Tensor:
    """Backward and forward differences (B, C, L) -> (B, 2C, L), zero at the ends, times INCREMENT_GAIN."""
    d = x[..., 1:] - x[..., :-1]
    zero = torch.zeros_like(x[..., :1])
    return INCREMENT_GAIN * torch.cat([torch.cat([zero, d], -1), torch.cat([d, zero], -1)], 1)


class DilatedBlock(nn.Module):
    """Residual block: centred dilated convolution, GELU, 1x1 convolution; (B, C, L) -> (B, C, L)."""

    def __init__(self, channels: int, dilation: int, kernel: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(
            channels,
            channels,
            kernel,
            dilation=dilation,
            padding=dilation * (kernel - 1) // 2,
            padding_mode="replicate",
            bias=False,
        )
        self.act = nn.GELU()
        self.mix = nn.Conv1d(channels, channels, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mix(self.act(self.conv(x)))


class TemporalEncoder(nn.Module):
    """1x1 input projection then one :class:`DilatedBlock` per dilation; (B, Cin, L) -> (B, C, L)."""

    def __init__(self, c_in: int, channels: int, dilations: tuple[int, ...], kernel: int) -> None:
        super().__init__()
        self.inp = nn.Conv1d(c_in, channels, 1, bias=False)
        self.blocks = nn.ModuleList([DilatedBlock(channels, d, kernel) for d in dilations])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        for b in self.blocks:
            h = b(h)
        return h


class PoseRefinerNet(nn.Module):
    """The two-stage refiner on normalised sequences.

    ``forward(x)`` takes X~ (B, 9, L) and returns (X1, Xs) (B, 9, L) each: the stage-1 output
    X~ - n_hf and the stage-2 output X1 - n_lf, both normalised.
    """

    def __init__(self, config: RefinerConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or RefinerConfig()
        if cfg.kernel % 2 != 1:
            raise ValueError(f"kernel must be odd for centred convolutions, got {cfg.kernel}")
        self.e1 = TemporalEncoder(2 * 9, cfg.channels1, STAGE1_DILATIONS, cfg.kernel)
        self.head1 = nn.Conv1d(cfg.channels1, 9, 1, bias=False)
        self.e2 = TemporalEncoder(2 * (9 + 9) + cfg.channels1, cfg.channels2, STAGE2_DILATIONS, cfg.kernel)
        self.head2 = nn.Conv1d(cfg.channels2, 9, 1, bias=False)
        for head in (self.head1, self.head2):
            nn.init.zeros_(head.weight)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f1 = self.e1(increments(x))
        x1 = x - self.head1(f1) / INCREMENT_GAIN
        f2 = self.e2(torch.cat([increments(torch.cat([x, x1], dim=1)), f1], dim=1))
        return x1, x1 - self.head2(f2) / INCREMENT_GAIN
