"""Compounding stages: ``compound.volume`` (posed B-mode frames -> volume) and ``sink.volume`` (write it)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mlrecon.compound.frame_poses import poses_at
from mlrecon.compound.grid import Grid, grid_from_frames
from mlrecon.compound.plus_config import HoleFillingElement
from mlrecon.compound.reconstruct import Reconstructor, Settings
from mlrecon.errors import UserError
from mlrecon.runtime.messages import Calibration, Image, Pose, Volume
from mlrecon.runtime.stage import InputPort, Out, OutputPort, Param, Stage, StageConfigError, register_stage

_FILLS = {
    "none": [],
    "gradient": [HoleFillingElement(type="GRADIENT_AWARE", size=9)],
    "stick": [HoleFillingElement(type="STICK", stick_length_limit=9, number_of_sticks=1)],
}


@register_stage("compound.volume")
class CompoundVolume(Stage):
    """Compound B-mode frames into a volume in the pose's frame (the camera): bin filling or trilinear splat.

    Each frame's pose is the pose stream interpolated on SE(3) at ``log_time - lag_s`` (lag from the
    calibration); frames without a usable pose, or within ``settle_s`` of the tracker regaining it after a
    missing pose, are skipped and counted. With ``bounds_m`` the grid is fixed
    and the volume grows frame by frame: a snapshot goes out every ``1 / snapshot_hz`` seconds of message
    time (``live_margin_m`` instead fixes the grid around the first frame, grown by the margin). Without
    it, frames are kept and compounded at the end of the stream into the grid enclosing them.
    The final, hole-filled volume is emitted at end of stream.
    """

    inputs = {
        "image": InputPort(Image, "B-mode frames (mono8)", queue=64),
        "pose": InputPort(Pose, "probe pose T_C_P", queue=256),
        "calibration": InputPort(Calibration, "image-to-probe T_P_I and lag", optional=True),
    }
    outputs = {
        "volume": OutputPort(Volume, "snapshots while compounding, then the final volume"),
        "coverage": OutputPort(
            Volume, "at the end: uint16 hit counts (pixels pasted per voxel, before hole filling)"
        ),
    }
    params = {
        "spacing_m": Param(float, 0.0005, "voxel size, m", min=1e-5, max=0.01),
        "interpolation": Param(
            str, "nearest", "nearest voxel or trilinear splat", choices=("nearest", "linear")
        ),
        "compounding": Param(str, "mean", "compounding mode", choices=("latest", "mean", "maximum")),
        "hole_filling": Param(str, "gradient", "hole filling at the end", choices=tuple(_FILLS)),
        "skip_unimaged": Param(
            bool,
            True,
            "do not paste the black pixels below the deepest echo of each column (no coupling there)",
        ),
        "max_gap_s": Param(float, 0.1, "skip frames whose neighbouring poses are further apart, s", min=0.0),
        "settle_s": Param(
            float,
            0.2,
            "skip frames this soon after the pose was regained (after a missing pose), s",
            min=0.0,
        ),
        "snapshot_hz": Param(
            float, 0.0, "snapshot rate with bounds_m, Hz of message time (0: none)", min=0.0
        ),
        "bounds_m": Param(
            list, [], "fixed grid [xmin, ymin, zmin, xmax, ymax, zmax] in m (empty: automatic)"
        ),
        "live_margin_m": Param(
            float,
            0.0,
            "with snapshot_hz and no bounds_m: grid = first frame grown by this margin, m",
            min=0.0,
        ),
        "max_extent_m": Param(float, 1.0, "refuse automatic grids larger than this, m", min=0.01),
        "max_memory_mb": Param(float, 2048.0, "refuse volumes whose buffers need more, MiB", min=1.0),
        "backend": Param(str, "numpy", "compute backend", choices=("numpy", "opencl")),
    }

    def setup(self) -> None:
        c = self.config
        self.settings = Settings(
            interpolation=c["interpolation"],
            compounding=c["compounding"],
            hole_filling=list(_FILLS[c["hole_filling"]]),
            skip_unimaged=c["skip_unimaged"],
            max_bytes=int(c["max_memory_mb"] * 2**20),
        )
        b = c["bounds_m"]
        if b and (
            len(b) != 6
            or not all(isinstance(x, (int, float)) for x in b)
            or not all(b[i] < b[i + 3] for i in range(3))
        ):
            raise StageConfigError(
                f"stage {self.name!r}: bounds_m must be [xmin, ymin, zmin, xmax, ymax, zmax] "
                f"with min < max, got {b!r}"
            )
        self.bounds = [float(x) for x in b]
        self.calibration: Calibration | None = None
        self.pose_t: list[int] = []
        self.pose_T: list[np.ndarray] = []
        self.pose_ok: list[bool] = []
        self.pending: list[tuple[int, np.ndarray]] = []
        self.posed: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.rec: Reconstructor | None = None
        self.skipped_missing = 0
        self.skipped_gap = 0
        self.skipped_settling = 0
        self.used = 0
        self.last_snapshot_ns: int | None = None
        self.last_t = 0

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        self.last_t = max(self.last_t, log_time_ns)
        if port == "calibration":
            self.calibration = payload
            return []
        if port == "pose":
            self.pose_t.append(log_time_ns)
            self.pose_T.append(np.asarray(payload.T, float))
            self.pose_ok.append(bool(payload.valid))
        elif port == "image":
            if payload.data.ndim != 2:
                raise StageConfigError(f"stage {self.name!r}: image frames must be single-channel B-mode")
            self.pending.append((log_time_ns, payload.data))
        self._resolve(final=False)
        return self._maybe_snapshot(log_time_ns)

    def _lag_ns(self) -> int:
        return int(round((self.calibration.lag_s if self.calibration else 0.0) * 1e9))

    def _resolve(self, final: bool) -> None:
        """Pose pending frames whose acquisition time is bracketed by pose samples (all at the end)."""
        if not self.pending or self.calibration is None:
            return
        last_pose = self.pose_t[-1] if self.pose_t else -(2**62)
        ready = [p for p in self.pending if final or p[0] - self._lag_ns() <= last_pose]
        if not ready:
            return
        self.pending = [p for p in self.pending if not (final or p[0] - self._lag_ns() <= last_pose)]
        fp = poses_at(
            np.array([r[0] for r in ready], np.int64),
            self.calibration.lag_s,
            np.array(self.pose_t, np.int64),
            np.array(self.pose_T).reshape(-1, 4, 4),
            np.array(self.pose_ok, bool),
            max_gap_s=self.config["max_gap_s"],
            settle_s=self.config["settle_s"],
        )
        self.skipped_missing += fp.missing
        self.skipped_gap += fp.gap
        self.skipped_settling += fp.settling
        T_P_I = np.asarray(self.calibration.image_to_probe, float)
        for (t, img), T, ok in zip(ready, fp.T, fp.ok, strict=True):
            if ok:
                self._paste(t, img, T @ T_P_I)

    def _paste(self, t: int, img: np.ndarray, T_C_I: np.ndarray) -> None:
        self.used += 1
        if not self.bounds and self.config["snapshot_hz"] > 0 and self.config["live_margin_m"] > 0:
            # Live without bounds: fix the grid around the first posed frame, grown by the margin.
            from mlrecon.compound.grid import clip_corners

            h, w = img.shape
            pts = (T_C_I @ clip_corners(w, h).T).T[:, :3]
            m = self.config["live_margin_m"]
            self.bounds = [*(pts.min(axis=0) - m).tolist(), *(pts.max(axis=0) + m).tolist()]
        if not self.bounds:
            self.posed.append((t, img, T_C_I))
            return
        if self.rec is None:
            lo, hi = np.array(self.bounds[:3]), np.array(self.bounds[3:])
            s = self.config["spacing_m"]
            dims = tuple(int(v) for v in np.floor((hi - lo) / s + 0.5).astype(int) + 1)
            grid = Grid(origin=lo, spacing=np.full(3, s), dims=(dims[0], dims[1], dims[2]))
            self.rec = self._reconstructor(grid, img)
        self.rec.add_frames(img[None], T_C_I[None])

    def _reconstructor(self, grid: Grid, img: np.ndarray) -> Reconstructor:
        try:
            return Reconstructor(
                grid, img.shape, self.settings, dtype=img.dtype, backend=self.config["backend"]
            )
        except UserError as e:
            raise StageConfigError(f"stage {self.name!r}: {e}") from None

    def _maybe_snapshot(self, t: int) -> list[Out]:
        hz = self.config["snapshot_hz"]
        if hz <= 0 or self.rec is None or self.rec.frames_added == 0:
            return []
        if self.last_snapshot_ns is not None and t - self.last_snapshot_ns < 1e9 / hz:
            return []
        self.last_snapshot_ns = t
        values, _ = self.rec.snapshot()
        return [Out("volume", t, self._volume(values))]

    def _volume(self, data: np.ndarray) -> Volume:
        assert self.rec is not None
        g = self.rec.grid
        return Volume(
            data=data,
            spacing=np.asarray(g.spacing, float).copy(),
            origin=np.asarray(g.origin).copy(),
            frame_id="camera",
        )

    def finish(self) -> Iterable[Out]:
        self._resolve(final=True)
        if self.calibration is None and self.pending:
            raise StageConfigError(f"stage {self.name!r}: no calibration arrived; cannot pose the frames")
        if self.posed:
            h, w = self.posed[0][1].shape
            T = np.stack([p[2] for p in self.posed])
            s = self.config["spacing_m"]
            try:
                grid = grid_from_frames(T, w, h, np.full(3, s), max_extent=self.config["max_extent_m"])
            except UserError as e:
                raise StageConfigError(f"stage {self.name!r}: {e}") from None
            self.rec = self._reconstructor(grid, self.posed[0][1])
            for i in range(0, len(self.posed), 16):
                chunk = self.posed[i : i + 16]
                self.rec.add_frames(np.stack([c[1] for c in chunk]), np.stack([c[2] for c in chunk]))
        skipped = self.skipped_missing + self.skipped_gap + self.skipped_settling
        if self.rec is None:
            raise StageConfigError(
                f"stage {self.name!r}: no frame had a usable pose ({skipped} skipped); no volume"
            )
        if skipped:
            self.context.log(
                f"{self.name}: {skipped} frames skipped ({self.skipped_missing} without a pose, "
                f"{self.skipped_gap} across a pose gap, {self.skipped_settling} while the pose settled "
                f"after being (re)gained), {self.used} compounded"
            )
        try:
            values, hits = self.rec.finish()
        except UserError as e:
            raise StageConfigError(f"stage {self.name!r}: {e}") from None
        coverage = np.minimum(hits, np.iinfo(np.uint16).max).astype(np.uint16)
        # the volume last, as before the coverage port existed (a consumer may take the last output)
        return [
            Out("coverage", self.last_t, self._volume(coverage)),
            Out("volume", self.last_t, self._volume(values)),
        ]


@register_stage("sink.volume")
class VolumeSink(Stage):
    """Write the last volume received to a .nrrd (or .mha) file, only inside the allowed output folders.

    ``path`` empty: ``volume.nrrd`` in the folder of the output recording (the last allowed folder, where
    ``mlrecon run`` puts the recording), or beside ``settings.run.output`` when the runtime provides it.
    With ``coverage`` wired, the last coverage (hit count) volume goes beside it as ``NAME.coverage.EXT``
    (``default.volume.nrrd`` -> ``default.volume.coverage.nrrd``).
    """

    inputs = {
        "volume": InputPort(Volume, "volumes; the last one is written", policy="latest"),
        "coverage": InputPort(
            Volume,
            "hit counts of the volume; the last one is written beside it",
            policy="latest",
            optional=True,
        ),
    }
    outputs: ClassVar[dict[str, OutputPort]] = {}
    params = {"path": Param(str, "", "output file (.nrrd or .mha); empty: beside the output recording")}

    def setup(self) -> None:
        p = self.config["path"]
        if p:
            target = self.context.writable_path(p)
        else:
            out = self.context.setting("run.output")
            if out:
                o = Path(out)
                target = self.context.writable_path(o.with_name(o.name.split(".")[0] + ".volume.nrrd"))
            elif self.context.write_roots:
                target = self.context.writable_path(Path(self.context.write_roots[-1]) / "volume.nrrd")
            else:
                raise StageConfigError(f"stage {self.name!r}: no path given and no output folder allowed")
        if target.suffix.lower() not in (".nrrd", ".mha"):
            raise StageConfigError(f"stage {self.name!r}: path {target} must end in .nrrd or .mha")
        self.target = target
        self.last: Volume | None = None
        self.last_coverage: Volume | None = None
        self.written: list[Path] = []

    def process(self, port: str, log_time_ns: int, payload: Any) -> Iterable[Out]:
        if port == "coverage":
            self.last_coverage = payload
        else:
            self.last = payload
        return []

    def finish(self) -> Iterable[Out]:
        from mlrecon.io.volume_io import coverage_path, write_volume

        if self.last is None:
            self.context.log("no volume arrived; nothing written")
            return []
        cov = self.last_coverage
        if cov is not None and np.shape(cov.data) != np.shape(self.last.data):
            self.context.log(
                f"coverage grid {np.shape(cov.data)} differs from the volume's {np.shape(self.last.data)} "
                "(not from the same compounding); coverage not written"
            )
            cov = None
        write_volume(self.target, self.last, coverage=None if cov is None else cov.data)
        self.written = [self.target] + ([coverage_path(self.target)] if cov is not None else [])
        return []

    def written_files(self) -> list[Path]:
        return list(self.written)
