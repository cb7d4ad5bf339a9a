"""The add-on's Blender-free half: numbers and file formats, numpy only, no bpy (in the manner of the
`io/` of Blender's glTF add-on). The Blender glue in ../ turns them into Blender data.

scales (colour scales, legends, label text), cloudprep (a cloud's arrays for Blender attributes,
thinning), framing (camera poses that frame a site), colmap (a COLMAP model's cameras and poses);
site/ holds the synthetic sites' own (../site/ is their Blender side).
"""
