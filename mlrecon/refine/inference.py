"""Pose Refiner inference with onnxruntime (no torch): offline on whole sequences, online on a sliding window.

Missing poses are interpolated for the network input (:func:`mlrecon.refine.gaps.fill_missing`) and stay
missing in the output; a sequence is split at gaps longer than ``max_gap`` frames and each segment is refined
on its own, with its own first-frame reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from mlrecon.refine.encoding import decode_poses, denormalise, encode_poses, normalise, reference
from mlrecon.refine.gaps import fill_missing, split_segments

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "pose_refiner.onnx"
Output = Literal["stage1", "stage2"]


class OnnxRefiner:
    """The exported network, run by onnxruntime on the CPU.

    Parameters
    ----------
    path : Path
        ONNX file written by :func:`mlrecon.refine.train.export_onnx`.
    threads : int
        Intra-op threads of onnxruntime.
    """

    def __init__(self, path: Path = DEFAULT_MODEL, threads: int = 1) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.path = Path(path)
        self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        self.output_names = [o.name for o in self.session.get_outputs()]
        if len(self.output_names) != 2 or self.session.get_inputs()[0].shape[1] != 9:
            raise ValueError(
                f"{self.path} is not a Pose Refiner model (expected input (1, 9, L), two outputs)"
            )

    def run_normalised(self, Xn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised sequence (9, L) -> (stage-1 output, stage-2 output), each (9, L) float64."""
        x = np.ascontiguousarray(Xn[None], dtype=np.float32)
        s1, s2 = self.session.run(self.output_names, {self.input_name: x})
        return s1[0].astype(np.float64), s2[0].astype(np.float64)

    def refine_dense(self, T: np.ndarray, output: Output = "stage2", pad: int = 0) -> np.ndarray:
        """Refine a gap-free pose sequence (N, 4, 4) -> (N, 4, 4).

        ``pad`` > 0 extends the sequence by up to ``pad`` frames at each end by point reflection of the
        encoded sequence about its end frame (``2 x_0 - x_k``: the motion continues at its end velocity)
        before the network, and drops them after: the network then sees no replicate-padded edge.
        """
        X = encode_poses(T)
        ref = reference(X)
        Xn = normalise(X, ref)
        n = Xn.shape[1]
        k = min(pad, n - 1)
        if k > 0:
            head = 2 * Xn[:, :1] - Xn[:, k:0:-1]
            tail = 2 * Xn[:, -1:] - Xn[:, -2 : -k - 2 : -1]
            Xn = np.concatenate([head, Xn, tail], axis=1)
        s1, s2 = self.run_normalised(Xn)
        out = s2 if output == "stage2" else s1
        return decode_poses(denormalise(out[:, k : k + n], ref))


def refine_sequence(
    refiner: OnnxRefiner,
    t: np.ndarray,
    T: np.ndarray,
    valid: np.ndarray,
    max_gap: int = 30,
    min_frames: int = 3,
    output: Output = "stage2",
    pad: int = 0,
) -> np.ndarray:
    """Offline refinement of a whole sequence with missing poses.

    Parameters
    ----------
    refiner : OnnxRefiner
    t : ndarray
        (N,) frame times, s.
    T : ndarray
        (N, 4, 4) poses; ignored where ``valid`` is false.
    valid : ndarray
        (N,) bool.
    max_gap : int
        Longer runs of missing frames split the sequence.
    min_frames : int
        Segments shorter than this are passed through unchanged.
    output : {"stage2", "stage1"}
        Which network output to use (stage 1 for the ablation).
    pad : int
        Frames of point-reflected extension at each end of a segment (:meth:`OnnxRefiner.refine_dense`).

    Returns
    -------
    ndarray
        (N, 4, 4) refined poses; missing frames keep their input value (callers keep them marked missing).
    """
    out = np.array(T, float, copy=True)
    for a, b in split_segments(valid, max_gap):
        if b - a < min_frames:
            continue
        dense = fill_missing(t[a:b], T[a:b], valid[a:b])
        ref = refiner.refine_dense(dense, output, pad)
        seg_valid = valid[a:b]
        out[a:b][seg_valid] = ref[seg_valid]
    return out


class OnlineRefiner:
    """Sliding-window online refinement with a fixed latency.

    Each new pose is appended to a buffer of at most ``window`` frames; the network runs on the buffer and the
    frame ``latency`` frames before the newest is emitted. So output k is available when input k + latency
    arrives: a latency of ``latency / rate`` seconds (the paper's offline setting is the limit of a latency as
    long as the scan). At the end of the stream :meth:`flush` emits the last ``latency`` frames from one
    final run.

    Missing poses enter the buffer as gaps; they are interpolated for the network input (held after the last
    valid pose) and emitted as missing. A gap longer than ``max_gap`` restarts the buffer.
    """

    def __init__(
        self,
        refiner: OnnxRefiner,
        window: int = 128,
        latency: int = 30,
        max_gap: int = 30,
        output: Output = "stage2",
    ) -> None:
        if not 0 <= latency < window:
            raise ValueError(f"latency must be in [0, window), got latency={latency}, window={window}")
        self.refiner, self.window, self.latency, self.max_gap, self.output = (
            refiner,
            window,
            latency,
            max_gap,
            output,
        )
        self._t: list[float] = []
        self._T: list[np.ndarray] = []
        self._valid: list[bool] = []
        self._keys: list[object] = []
        self._pending = 0  # frames at the end of the buffer not yet emitted
        self._gap = 0  # current run of missing frames

    def _run(self) -> np.ndarray:
        t = np.asarray(self._t)
        T = np.stack(self._T)
        valid = np.asarray(self._valid)
        if not valid.any():
            return T
        out = T.copy()
        dense = fill_missing(t, T, valid)
        ref = self.refiner.refine_dense(dense, self.output)
        out[valid] = ref[valid]
        return out

    def _emit(self, out: np.ndarray, count: int) -> list[tuple[object, np.ndarray | None]]:
        n = len(self._T)
        res: list[tuple[object, np.ndarray | None]] = []
        for i in range(n - self._pending, n - self._pending + count):
            res.append((self._keys[i], out[i] if self._valid[i] else None))
        self._pending -= count
        return res

    def _clear(self) -> None:
        self._t, self._T, self._valid, self._keys = [], [], [], []
        self._pending = 0

    def push(self, key: object, t: float, T: np.ndarray | None) -> list[tuple[object, np.ndarray | None]]:
        """Add one frame (``T`` None when missing).

        Returns the (key, refined pose or None when missing) pairs now due, in input order.
        """
        res: list[tuple[object, np.ndarray | None]] = []
        if T is None:
            self._gap += 1
            if self._gap > self.max_gap:
                res += self.flush()
                self._clear()
                res.append((key, None))
                return res
        else:
            self._gap = 0
        self._t.append(float(t))
        self._T.append(np.eye(4) if T is None else np.asarray(T, float))
        self._valid.append(T is not None)
        self._keys.append(key)
        self._pending += 1
        if len(self._T) > self.window:
            for buf in (self._t, self._T, self._valid, self._keys):
                del buf[0]
        if self._pending <= self.latency:
            return res
        if not self._valid[len(self._T) - self._pending]:
            return res + self._emit(np.stack(self._T), 1)
        return res + self._emit(self._run(), self._pending - self.latency)

    def flush(self) -> list[tuple[object, np.ndarray | None]]:
        """Emit every frame still owed (end of stream)."""
        if self._pending == 0:
            return []
        return self._emit(self._run(), self._pending)
