"""Files in and out: PLY, LAS, photos and EXIF, COLMAP cameras, the debris table, the editable tables."""
