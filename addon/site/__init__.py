"""Synthetic jobsites with known truth: authoring and headless rendering in Blender (issue 3).

Modules without bpy: geometry (meshes), layout (the site a spec and seed give), flight (camera
poses), exr (render passes), truth (COLMAP model, objects.json, PNG, cloud). With bpy: materials,
build (the scene), render (Cycles and passes), pipeline (make_site), ui (operator and panel).
"""
