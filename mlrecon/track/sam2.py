"""SAM 2 through onnxruntime in samexporter's layout: pre- and post-processing and the two sessions.

Encoder ``image`` float32 [1, 3, 1024, 1024] -> ``high_res_feats_0`` [1, 32, 256, 256], ``high_res_feats_1``
[1, 64, 128, 128], ``image_embed`` [1, 256, 64, 64]. Decoder inputs ``image_embed``, ``high_res_feats_0``,
``high_res_feats_1``, ``point_coords`` [L, P, 2] (1024-pixel coordinates), ``point_labels`` [L, P]
(1 foreground, 0 background, 2 / 3 box corners, -1 padding), ``mask_input`` [L, 1, 256, 256],
``has_mask_input`` [L]; outputs ``masks`` [L, 3, 256, 256] logits and ``iou_predictions`` [L, 3].

Pre-processing as samexporter does it: the image is resized so that its longer side is 1024 (aspect kept,
bilinear), normalised with the ImageNet mean and std in 0-255 units, and padded at the right and bottom to
1024 x 1024. A prompt point (u, v) in image pixels becomes ``(u, v) * 1024 / max(H, W)``. Post-processing:
the chosen mask's 256 x 256 logits are upsampled to 1024 x 1024, the padding is cropped away, the rest is
resized to the image size and thresholded at 0.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mlrecon.runtime.stage import StageConfigError

SIZE = 1024
LOWRES = 256
MEAN = np.array([123.675, 116.28, 103.53], np.float32)
STD = np.array([58.395, 57.12, 57.375], np.float32)
ENCODER_INPUTS = ("image",)
ENCODER_OUTPUTS = ("high_res_feats_0", "high_res_feats_1", "image_embed")
DECODER_INPUTS = (
    "image_embed",
    "high_res_feats_0",
    "high_res_feats_1",
    "point_coords",
    "point_labels",
    "mask_input",
    "has_mask_input",
)
DECODER_OUTPUTS = ("masks", "iou_predictions")


def resize_bilinear(img: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Bilinear resize of (H, W) or (H, W, C) float arrays with pixel-centre alignment (half-pixel)."""
    H, W = img.shape[:2]
    ys = (np.arange(out_h) + 0.5) * (H / out_h) - 0.5
    xs = (np.arange(out_w) + 0.5) * (W / out_w) - 0.5
    y0 = np.clip(np.floor(ys).astype(np.int64), 0, H - 1)
    x0 = np.clip(np.floor(xs).astype(np.int64), 0, W - 1)
    y1 = np.clip(y0 + 1, 0, H - 1)
    x1 = np.clip(x0 + 1, 0, W - 1)
    wy = np.clip(ys - y0, 0.0, 1.0)
    wx = np.clip(xs - x0, 0.0, 1.0)
    a = img.astype(np.float32)
    if a.ndim == 2:
        a = a[..., None]
    top = a[y0][:, x0] * (1 - wx)[None, :, None] + a[y0][:, x1] * wx[None, :, None]
    bot = a[y1][:, x0] * (1 - wx)[None, :, None] + a[y1][:, x1] * wx[None, :, None]
    out = top * (1 - wy)[:, None, None] + bot * wy[:, None, None]
    return out[..., 0] if img.ndim == 2 else out


@dataclasses.dataclass
class Preprocessed:
    """The encoder input (1, 3, 1024, 1024) float32 and the scale from image pixels to 1024 pixels."""

    tensor: np.ndarray
    scale: float
    height: int
    width: int


def preprocess(rgb: np.ndarray) -> Preprocessed:
    """(H, W, 3) uint8 RGB -> samexporter's encoder input (see the module docstring)."""
    H, W = rgb.shape[:2]
    s = SIZE / max(H, W)
    nh, nw = int(round(H * s)), int(round(W * s))
    x = (resize_bilinear(rgb, nh, nw) - MEAN) / STD
    pad = np.zeros((SIZE, SIZE, 3), np.float32)
    pad[:nh, :nw] = x
    return Preprocessed(np.ascontiguousarray(pad.transpose(2, 0, 1)[None]), s, H, W)


def box_prompt(box_xyxy: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """A box (x0, y0, x1, y1) in image pixels -> ``point_coords`` [1, 2, 2] and ``point_labels`` [1, 2]."""
    b = np.asarray(box_xyxy, np.float32).reshape(2, 2) * np.float32(scale)
    return b[None], np.array([[2.0, 3.0]], np.float32)


def postprocess(masks: np.ndarray, iou: np.ndarray, pre: Preprocessed) -> tuple[np.ndarray, int, float]:
    """Decoder outputs -> (H, W) bool mask of the best-scoring of the 3 masks, its index and its IoU score.

    Parameters
    ----------
    masks : ndarray
        [1, 3, 256, 256] logits.
    iou : ndarray
        [1, 3] predicted IoU.
    pre : Preprocessed
        The frame's pre-processing (scale and size).
    """
    k = int(np.argmax(iou[0]))
    logits = resize_bilinear(masks[0, k], SIZE, SIZE)
    nh, nw = int(round(pre.height * pre.scale)), int(round(pre.width * pre.scale))
    logits = resize_bilinear(logits[:nh, :nw], pre.height, pre.width)
    return logits > 0.0, k, float(iou[0, k])


def mask_box(mask: np.ndarray, margin_px: float = 0.0) -> np.ndarray | None:
    """Bounding box (x0, y0, x1, y1) of a (H, W) mask in pixels, grown by ``margin_px``; None if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    H, W = mask.shape
    return np.array(
        [
            max(xs.min() - margin_px, 0),
            max(ys.min() - margin_px, 0),
            min(xs.max() + margin_px, W - 1),
            min(ys.max() + margin_px, H - 1),
        ],
        float,
    )


def _session(path: Path, param: str, names_in: tuple[str, ...], names_out: tuple[str, ...]):  # type: ignore[no-untyped-def]
    import onnxruntime as ort

    if not path.is_file():
        raise StageConfigError(f"{param}: {path} does not exist (give the path of the SAM 2 ONNX file)")
    try:
        s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as e:
        raise StageConfigError(f"{param}: {path} is not a loadable ONNX model ({e})") from None
    have_in = {i.name for i in s.get_inputs()}
    have_out = {o.name for o in s.get_outputs()}
    if not set(names_in) <= have_in or not set(names_out) <= have_out:
        raise StageConfigError(
            f"{param}: {path} has inputs {sorted(have_in)} and outputs {sorted(have_out)}, expected inputs "
            f"{list(names_in)} and outputs {list(names_out)} (samexporter's SAM 2 layout)"
        )
    return s


class Sam2:
    """SAM 2 encoder + decoder sessions with box prompts.

    Parameters
    ----------
    encoder, decoder : Path
        The two ONNX files.
    """

    def __init__(self, encoder: Path, decoder: Path) -> None:
        self.enc = _session(encoder, "encoder", ENCODER_INPUTS, ENCODER_OUTPUTS)
        self.dec = _session(decoder, "decoder", DECODER_INPUTS, DECODER_OUTPUTS)

    def segment(self, rgb: np.ndarray, box_xyxy: np.ndarray) -> tuple[np.ndarray, float]:
        """(H, W) bool mask of the object in the box, and the decoder's IoU estimate."""
        pre = preprocess(rgb)
        f0, f1, emb = self.enc.run(list(ENCODER_OUTPUTS), {"image": pre.tensor})
        coords, labels = box_prompt(box_xyxy, pre.scale)
        masks, iou = self.dec.run(
            list(DECODER_OUTPUTS),
            {
                "image_embed": emb,
                "high_res_feats_0": f0,
                "high_res_feats_1": f1,
                "point_coords": coords,
                "point_labels": labels,
                "mask_input": np.zeros((1, 1, LOWRES, LOWRES), np.float32),
                "has_mask_input": np.zeros(1, np.float32),
            },
        )
        m, _, score = postprocess(np.asarray(masks), np.asarray(iou), pre)
        return m, score
