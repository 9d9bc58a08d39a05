"""Compounding posed B-mode frames into volumes: bin filling, interpolation, hole filling.

Modules: :mod:`grid` (extent, fixed-point pixel-to-voxel matrices, memory estimate), :mod:`masks` (clip
rectangle, fan), :mod:`hits` (where pixels land), :mod:`accumulate` (numpy compounding, PLUS arithmetic),
:mod:`opencl_backend` (the OpenCL kernels' wrapper), :mod:`holefill` / :mod:`holefill_opencl` (hole filling),
:mod:`reconstruct` (the :class:`~mlrecon.compound.reconstruct.Reconstructor`), :mod:`frame_poses` (lag and
SE(3) pose interpolation), :mod:`recording` (MCAP input), :mod:`plus_config` / :mod:`plus_input` (PLUS
configurations and sequences). See docs/compounding.md.
"""
