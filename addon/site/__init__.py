"""Synthetic jobsites with known truth: authoring and headless rendering in Blender (issue 3).

The Blender side: materials, build (the scene), render_view (Cycles settings and one view's photo
and passes), effects (a drone camera's flaws on the photo), sitedir (make_site: a spec to a
resumable SITEDIR), site_ui (operator and panel). What needs no bpy (geometry, layout, negatives,
flight, exr, truth) is in ../io/site/.
"""
