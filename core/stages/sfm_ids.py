"""Number a feature database's images, cameras, rigs and frames in the photos' name order.

pycolmap's extractor writes each image to the database when its thread finishes it, so its ids follow
the threads' finishing order, which changes from run to run: two runs of the 12 MP survey numbered 20
of its 60 photos differently. The matcher and the mapper visit images by id, so two runs then gave
other models (3.91 and 3.93 M points, other volumes) from the same photos. Renumbering after the
extraction keeps its threads and makes the ids, and so every later step, the same each run.

This edits COLMAP's database schema (as pycolmap 4.2 writes it) with SQL, before any match exists;
tests/test_sfm_ids.py checks the result through pycolmap; tests/test_reconstruct.py that two fresh
reconstructions give the same model.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

# Ids are moved out of the way first, so that no two rows ever share one in the middle of the renumbering
# (the CHECK on images allows ids up to 2^31 - 1).
_OFFSET = 1_000_000_000
_CAMERA_SENSOR = 0  # COLMAP's SensorType.CAMERA


def _ranks(pairs: list[tuple[int, int]]) -> dict[int, int]:
    """old id -> new id (1, 2, ...), by each old id's sort key, the smallest key it has."""
    first: dict[int, int] = {}
    for old, key in pairs:
        first[old] = min(key, first.get(old, key))
    return {old: rank for rank, old in enumerate(sorted(first, key=lambda o: (first[o], o)), start=1)}


def _renumber(con: sqlite3.Connection, remap: dict[int, int], columns: list[tuple[str, str, str]]) -> None:
    """Apply `remap` to each (table, column, extra condition) in two passes through _OFFSET."""
    if all(old == new for old, new in remap.items()):
        return
    con.execute("DROP TABLE IF EXISTS temp.remap")
    con.execute("CREATE TEMP TABLE remap (old INTEGER PRIMARY KEY, new INTEGER NOT NULL)")
    con.executemany("INSERT INTO remap VALUES (?, ?)", list(remap.items()))
    for table, column, condition in columns:
        where = f"{column} IN (SELECT old FROM remap)" + (f" AND {condition}" if condition else "")
        con.execute(f"UPDATE {table} SET {column} = (SELECT new FROM remap WHERE old = {column}) + {_OFFSET} "
                    f"WHERE {where}")  # fmt: skip
        back = f"{column} > {_OFFSET}" + (f" AND {condition}" if condition else "")
        con.execute(f"UPDATE {table} SET {column} = {column} - {_OFFSET} WHERE {back}")
    con.execute("DROP TABLE temp.remap")


def number_by_name(db: Path) -> bool:
    """Renumber `db`'s images (and their cameras, rigs and frames) in name order; True if anything moved.
    Only for a database without matches: pair ids are made of image ids."""
    con = sqlite3.connect(db)
    try:
        if con.execute("SELECT COUNT(*) FROM matches").fetchone()[0] or con.execute(
            "SELECT COUNT(*) FROM two_view_geometries"
        ).fetchone()[0]:
            raise RuntimeError(f"{db}: images can only be renumbered before matching")
        images = con.execute("SELECT image_id, name, camera_id FROM images").fetchall()
        by_name = {name: rank for rank, name in enumerate(sorted(name for _, name, _ in images))}
        image_ids = _ranks([(i, by_name[name]) for i, name, _ in images])
        camera_ids = _ranks([(c, by_name[name]) for _, name, c in images])
        camera_of_rig = con.execute("SELECT rig_id, ref_sensor_id FROM rigs WHERE ref_sensor_type = ?",
                                    (_CAMERA_SENSOR,)).fetchall()  # fmt: skip
        rig_ids = _ranks([(r, camera_ids.get(c, len(camera_ids) + c)) for r, c in camera_of_rig])
        frame_image = con.execute("SELECT frame_id, data_id FROM frame_data WHERE sensor_type = ?",
                                  (_CAMERA_SENSOR,)).fetchall()  # fmt: skip
        frame_ids = _ranks([(f, image_ids.get(i, len(image_ids) + i)) for f, i in frame_image])
        prior_image = con.execute("SELECT pose_prior_id, corr_data_id FROM pose_priors WHERE corr_sensor_type = ?",
                                  (_CAMERA_SENSOR,)).fetchall()  # fmt: skip
        prior_ids = _ranks([(p, image_ids.get(i, len(image_ids) + i)) for p, i in prior_image])
        camera = f"sensor_type = {_CAMERA_SENSOR}"
        prior, ref = f"corr_sensor_type = {_CAMERA_SENSOR}", f"ref_sensor_type = {_CAMERA_SENSOR}"
        with con:
            _renumber(con, image_ids, [("images", "image_id", ""), ("keypoints", "image_id", ""),
                                       ("descriptors", "image_id", ""), ("frame_data", "data_id", camera),
                                       ("pose_priors", "corr_data_id", prior)])  # fmt: skip
            _renumber(con, camera_ids, [("cameras", "camera_id", ""), ("images", "camera_id", ""),
                                        ("frame_data", "sensor_id", camera), ("rig_sensors", "sensor_id", camera),
                                        ("rigs", "ref_sensor_id", ref),
                                        ("pose_priors", "corr_sensor_id", prior)])  # fmt: skip
            _renumber(con, rig_ids, [("rigs", "rig_id", ""), ("rig_sensors", "rig_id", ""), ("frames", "rig_id", "")])
            _renumber(con, frame_ids, [("frames", "frame_id", ""), ("frame_data", "frame_id", "")])
            _renumber(con, prior_ids, [("pose_priors", "pose_prior_id", "")])
        moved = any(o != n for m in (image_ids, camera_ids, rig_ids, frame_ids, prior_ids) for o, n in m.items())
    finally:
        con.close()
    return moved


__all__ = ["number_by_name"]
