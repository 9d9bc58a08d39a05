"""Simulator: 10 s of 640x480 RGB-D at 30 Hz + B-mode at 20 Hz into a zstd MCAP; wall time vs real time.

Reports the end-to-end wall time of ``write_recording`` (render, sensor noise, B-mode, protobuf encoding,
zstd MCAP writing), its ratio to the simulated duration (``realtime_ratio`` < 1 is faster than real time),
the CPU time of this process (``cpu_s``: less sensitive than wall time to other jobs on a shared machine),
the file size, and a per-frame split. The baseline, measured on the same frames in the same run, is the
naive renderer: the whole scene (table, phantom, probe, hand) re-rasterised at full frame every frame, against
ours (static scene rendered once, moving objects rasterised in their pixel box and z-merged);
``render_speedup`` = naive CPU ms per frame / ours CPU ms per frame.

Options: ``seconds=S`` (default 10, quick 2), ``resolution=WxH`` (default 640x480), ``phantom=A|B|C``,
``mode=...``, ``probe_mesh=FILE.stl``, ``frames=N`` frames for the render comparison (default 30, quick 10).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from mlrecon.render.rasterizer import render_scene
from mlrecon.sim.recording import SimConfig, Simulation, parse_resolution, write_recording


def run(options: dict[str, Any]) -> dict[str, Any]:
    quick = bool(options.get("quick"))
    seconds = float(options.get("seconds", 2.0 if quick else 10.0))
    w, h = parse_resolution(str(options.get("resolution", "640x480")))
    n_cmp = int(options.get("frames", 10 if quick else 30))
    cfg = SimConfig(
        phantom=str(options.get("phantom", "A")),
        mode=str(options.get("mode", "back-and-forth")),
        seconds=seconds,
        seed=int(options.get("seed", 0)),
        width=w,
        height=h,
        probe_mesh=options.get("probe_mesh") or None,
    )
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "bench.mcap"
        t0, c0 = time.perf_counter(), time.process_time()
        res = write_recording(cfg, out, write_labels=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        size = out.stat().st_size
    # Render comparison on the same frames: ours (static + crop) vs the naive full re-render.
    sim = Simulation(SimConfig(**{**cfg.__dict__, "seconds": max(n_cmp / cfg.camera_hz, 0.1)}))
    assert sim.phantom is not None
    from mlrecon.sim.hand import grip_flexion
    from mlrecon.sim.scene import FreehandScene

    scene = FreehandScene(sim.phantom, sim.probe.mesh, sim.K, w, h, np.random.default_rng(0))
    t = np.arange(n_cmp) / cfg.camera_hz
    poses = scene.T_C_Ph @ sim.trajectory.poses(t)
    flex = grip_flexion(t, np.random.default_rng(1))
    phantom_mesh = sim.phantom.mesh()
    t1 = time.process_time()
    ours = [scene.render(poses[k], flex[k]) for k in range(n_cmp)]
    ours_ms = (time.process_time() - t1) / n_cmp * 1e3
    t2 = time.process_time()
    naive = []
    for k in range(n_cmp):
        naive.append(
            render_scene(
                [
                    (scene.table, scene.T_C_W, None),
                    (phantom_mesh, scene.T_C_Ph, None),
                    (scene.probe_mesh, poses[k], None),
                    (scene.hand.mesh(flex[k]), poses[k], None),
                ],
                scene.K,
                w,
                h,
                background=(40, 40, 45),
            )
        )
    naive_ms = (time.process_time() - t2) / n_cmp * 1e3
    same = all(np.array_equal(a.depth, b.depth) for a, b in zip(ours, naive, strict=True))
    n_cam = res["messages"]["/camera/color"]
    n_us = res["messages"]["/us/image"]
    return {
        "seconds_simulated": seconds,
        "resolution": f"{w}x{h}",
        "camera_frames": n_cam,
        "us_frames": n_us,
        "wall_s": round(wall, 3),
        "realtime_ratio": round(wall / seconds, 4),
        "cpu_s": round(cpu, 3),
        "cpu_realtime_ratio": round(cpu / seconds, 4),
        "within_60s_for_10s": bool(wall / seconds * 10.0 <= 60.0),
        "file_mb": round(size / 1e6, 2),
        "mb_per_s": round(size / 1e6 / seconds, 2),
        "ms_per_camera_frame_all_in": round(wall / max(n_cam, 1) * 1e3, 2),
        "render_ours_cpu_ms": round(ours_ms, 2),
        "render_naive_cpu_ms": round(naive_ms, 2),
        "render_speedup": round(naive_ms / max(ours_ms, 1e-9), 3),
        "render_depth_identical": same,
    }
