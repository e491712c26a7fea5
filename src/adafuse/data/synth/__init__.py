"""InOutDoor-Sim: a procedural stand-in for the InOutDoor RGB-D People dataset.

geometry (camera, primitives, ray-casting kernels) -> render (z-buffer, deferred shading) ->
materials, people, world (what is in the scene) -> sensors (light, RGB camera, depth sensor) ->
sequences (robot scripts, presets) -> frames (one sequence, annotated) -> dataset (files on disk).
"""
