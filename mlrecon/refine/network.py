"""The dual-stage Pose Refiner network (paper section 2), in torch. Training and export only.

Input and outputs are normalised pose sequences (B, 9, L) (see :mod:`mlrecon.refine.encoding`):

- stage 1, E1: a dilated temporal CNN with dilations 1, 2, 4, 8, 16 predicts the high-frequency jitter
  n_hf; X1 = X~ - n_hf;
- fusion: concat(X~, X1, stage-1 features) along channels;
- stage 2, E2: a dilated temporal CNN with dilations 1, 2, ..., 128 predicts the low-frequency bias n_lf;
  the normalised refined sequence is X1 - n_lf (denormalised outside: X* = Lambda (X1 - n_lf) + x_ref).

Convolutions are non-causal (offline), centred, with replicate padding so the output length equals the input
length. Each block is ``x + W1x1(GELU(conv_k,d(x)))``: one dilated convolution per dilation, so with kernel
size k stage 1 sees ``1 + (k-1) * 31`` frames (63 for k = 3) and stage 2 adds ``(k-1) * 255`` (510), a total
receptive field of 573 frames (19 s at 30 Hz), longer than the training windows. No normalisation layer
mixes time, so the receptive fields are exact. The output heads start at zero: an untrained network is the
identity.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

STAGE1_DILATIONS: tuple[int, ...] = (1, 2, 4, 8, 16)
STAGE2_DILATIONS: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128)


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
        r1 = 1 + (self.kernel - 1) * sum(STAGE1_DILATIONS)
        return r1, r1 + (self.kernel - 1) * sum(STAGE2_DILATIONS)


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
        )
        self.act = nn.GELU()
        self.mix = nn.Conv1d(channels, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.mix(self.act(self.conv(x)))


class TemporalEncoder(nn.Module):
    """1x1 input projection then one :class:`DilatedBlock` per dilation; (B, Cin, L) -> (B, C, L)."""

    def __init__(self, c_in: int, channels: int, dilations: tuple[int, ...], kernel: int) -> None:
        super().__init__()
        self.inp = nn.Conv1d(c_in, channels, 1)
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
        self.e1 = TemporalEncoder(9, cfg.channels1, STAGE1_DILATIONS, cfg.kernel)
        self.head1 = nn.Conv1d(cfg.channels1, 9, 1)
        self.e2 = TemporalEncoder(9 + 9 + cfg.channels1, cfg.channels2, STAGE2_DILATIONS, cfg.kernel)
        self.head2 = nn.Conv1d(cfg.channels2, 9, 1)
        for head in (self.head1, self.head2):
            nn.init.zeros_(head.weight)
            if head.bias is not None:
                nn.init.zeros_(head.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f1 = self.e1(x)
        x1 = x - self.head1(f1)
        f2 = self.e2(torch.cat([x, x1, f1], dim=1))
        return x1, x1 - self.head2(f2)
