"""The Blender-free half of the synthetic sites (../../site/ builds and renders them in Blender).

geometry (meshes), layout (the site a spec and seed give), negatives (hard negatives), flight
(camera poses), exr (reading the render passes), truth (COLMAP model, objects.json, PNG, cloud).
"""
