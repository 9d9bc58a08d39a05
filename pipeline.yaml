# MLRecon default pipeline: markerless tracking with failure recovery, pose refinement, compounding.
# Input: a recording with /camera/{color,depth,calibration}, /us/image and /calibration/image_to_probe
# (`mlrecon simulate` makes one; `mlrecon run` with no arguments simulates recordings/default.mcap on first use).
# Swap a stage by editing its `uses:` line (`mlrecon stages` lists them), or override any param with
# `--set STAGE.PARAM=VALUE`; `--set probe.mesh=FILE.stl` retargets the whole tracking chain to another probe.
seed: 0
# probe:
#   mesh: FILE.stl        # the probe's CAD model (mm); unset: the generated default linear probe
#   mesh_frame: auto      # auto: find the transducer face from the shape; as-is: the STL is already in {P}
record: all

stages:
  - name: segment
    uses: segment.reference          # or segment.sam2 with user-supplied SAM 2 ONNX files
    inputs: {color: /camera/color, depth: /camera/depth, calibration: /camera/calibration,
             pose: /probe/pose/raw}   # the tracked pose's box picks the probe's piece of the mask
    outputs: {mask: /probe/mask}

  - name: track
    uses: track.icg                  # or track.foundationpose with user-supplied ONNX files
    inputs: {color: /camera/color, depth: /camera/depth, calibration: /camera/calibration,
             reinit: /probe/pose/reinit, divergence: /probe/divergence}
    outputs: {tracked: /probe/pose/tracked, raw: /probe/pose/raw,    # raw: unheld, for the detector
              uncertainty: /probe/track/uncertainty,   # the pose's rotation std, deg (plot it in Rerun)
              backfilled: /probe/track/backfilled}     # poses filled by tracking backwards: s before the reinit

  - name: detect
    uses: detect.divergence
    inputs: {mask: /probe/mask, depth: /camera/depth, calibration: /camera/calibration,
             pose: /probe/pose/raw, color: /camera/color}   # color: the twin check's colour evidence
    outputs: {divergence: /probe/divergence}

  - name: reinit
    uses: reinit.global
    inputs: {divergence: /probe/divergence, mask: /probe/mask, color: /camera/color,
             depth: /camera/depth, calibration: /camera/calibration,
             pose: /probe/pose/raw}   # the last trusted pose decides a 180-degree twin the frame cannot
    outputs: {pose: /probe/pose/reinit, twin: /probe/pose/reinit/twin}   # twin: 1 decided, 0 undecided (a half-turn-symmetric probe)

  - name: refine
    uses: refine.pose_refiner       # or refine.kalman | refine.median | refine.mean | refine.one_euro | refine.none
    inputs: {pose: /probe/pose/tracked}
    outputs: {pose: /probe/pose/refined}

  - name: compound
    uses: compound.volume
    inputs: {image: /us/image, pose: /probe/pose/refined, calibration: /calibration/image_to_probe}
    outputs: {volume: /volume, coverage: /volume/coverage}   # coverage: hit counts, for scoring and QA

  - name: save-volume
    uses: sink.volume
    inputs: {volume: /volume, coverage: /volume/coverage}   # writes NAME.volume.nrrd and NAME.volume.coverage.nrrd
