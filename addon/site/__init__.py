"""Synthetic jobsites with known truth: authoring and headless rendering in Blender (issue 3).

The Blender side: materials, build (the scene), render (Cycles and passes), effects (a drone
camera's flaws on the photo), pipeline (make_site), ui (operator and panel). What needs no bpy
(geometry, layout, negatives, flight, exr, truth) is in ../io/site/.
"""
