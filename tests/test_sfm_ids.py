"""A feature database numbered in the photos' name order, whatever order the extractor's threads finished in."""

from __future__ import annotations

import shutil
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from debris_twin.stages.sfm_ids import _renumber, number_by_name
from sites import brighton_beach

BRIGHTON = brighton_beach()
pytestmark = pytest.mark.skipif(BRIGHTON is None, reason="shared/data/brighton_beach is not here")
NAMES = ["DJI_0019.JPG", "DJI_0020.JPG", "DJI_0021.JPG", "DJI_0026.JPG", "DJI_0027.JPG"]


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> Path:
    import pycolmap

    db = tmp_path_factory.mktemp("ids") / "database.db"
    options = pycolmap.FeatureExtractionOptions()
    options.max_image_size = 400
    options.sift.max_num_features = 500
    pycolmap.extract_features(db, BRIGHTON / "images", image_names=NAMES, camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=options, device=pycolmap.Device.cpu)  # fmt: skip
    return db


def _by_name(db: Path) -> dict[str, tuple]:
    """Per image name: its keypoints, its frame's rig and its pose prior, as pycolmap reads them."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    try:
        frames = {d.id: f for f in database.read_all_frames() for d in f.data_ids}
        priors = {p.corr_data_id.id: p.position for p in database.read_all_pose_priors()}
        return {im.name: (im.image_id, database.read_keypoints(im.image_id), frames[im.image_id].rig_id,
                          priors.get(im.image_id)) for im in database.read_all_images()}  # fmt: skip
    finally:
        database.close()


def test_images_are_numbered_in_name_order_with_their_data(features, tmp_path):
    db = tmp_path / "database.db"
    shutil.copyfile(features, db)
    before = _by_name(db)
    # As a run whose threads finished the other way round would have numbered them.
    n = len(NAMES)
    with closing(sqlite3.connect(db)) as con, con:
        reverse = {i: n + 1 - i for i in range(1, n + 1)}
        _renumber(con, reverse, [("images", "image_id", ""), ("keypoints", "image_id", ""),
                                 ("descriptors", "image_id", ""), ("frame_data", "data_id", "sensor_type = 0"),
                                 ("pose_priors", "corr_data_id", "corr_sensor_type = 0")])  # fmt: skip
        _renumber(con, reverse, [("frames", "frame_id", ""), ("frame_data", "frame_id", "")])
    scrambled = _by_name(db)
    assert [scrambled[name][0] for name in NAMES] != list(range(1, n + 1))
    assert number_by_name(db) is True
    after = _by_name(db)
    assert [after[name][0] for name in NAMES] == list(range(1, n + 1))
    for name in NAMES:
        assert np.array_equal(after[name][1], before[name][1]), name
        assert after[name][2] == before[name][2]
        assert np.array_equal(after[name][3], before[name][3]), name
    assert number_by_name(db) is False  # already in order


def n_pairs_of_neighbours(n: int) -> int:
    return n - 1  # at least each photo with the next along its line


def test_the_renumbered_database_matches_like_any(features, tmp_path):
    import pycolmap

    db = tmp_path / "database.db"
    shutil.copyfile(features, db)
    number_by_name(db)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    database = pycolmap.Database.open(str(db))
    try:
        _, inliers = database.read_two_view_geometry_num_inliers()
    finally:
        database.close()
    assert sum(k >= 15 for k in inliers) >= n_pairs_of_neighbours(len(NAMES))
    with pytest.raises(RuntimeError, match="before matching"):
        number_by_name(db)
