"""The dense images are sized for the measuring grid, not for the finest the photos allow."""

import pytest

from debris_twin.stages.dense import choose_dense_size
from debris_twin.stages.density import POINTS_PER_CELL_SIDE, dense_size, kept
from debris_twin.stages.reconstruct import ReconstructOptions


@pytest.mark.parametrize(("per_pixel", "photos", "size", "dense_cm", "words"), [
    # 4000 x 3000 photos (issue #26's size) flown at 1 cm: 2.5 cm, two dense pixels per side of a 5 cm
    # cell, not 1 cm (which would be 6.25 times the points).
    (0.01, 4000, 1600, 2.5, "1600 of the photos' 4000 px: a ground sample of 2.50 cm, 2 per side of the 5 cm "
                            "measuring grid; the photos' 1.00 cm would give 6.2 times the points"),
    # The case study's 1600 px photos at 2.3 cm: 1480 px, which measured better than 1120 (README, `run`).
    (0.02313, 1600, 1480, 2.5, "1480 of the photos' 1600 px"),
    # The demo's 800 px photos at 3 cm: coarser than the aim already, used whole (as before).
    (0.030, 800, 800, 3.0, "the photos' full 800 px: their ground sample, 3.00 cm, is no finer than the aim of "
                           "2.50 cm"),
])  # fmt: skip
def test_the_dense_size_gives_two_pixels_per_side_of_a_grid_cell(per_pixel, photos, size, dense_cm, words):
    chosen, record = dense_size(None, {"per_pixel": per_pixel, "image_size": photos}, False, 0.05, 1600)
    assert chosen == size == record["px"]
    assert record["ground_sample_m"] == pytest.approx(dense_cm / 100, rel=0.01)
    assert record["points_per_cell_side"] == POINTS_PER_CELL_SIDE == 2
    assert words in record["reason"]
    # reconstruct's own entry point gives the same size
    assert choose_dense_size(ReconstructOptions(), {"per_pixel": per_pixel, "image_size": photos}, False) == size


def test_a_coarser_grid_asks_for_coarser_images_and_the_override_and_floor_hold():
    gsd = {"per_pixel": 0.01, "image_size": 4000}
    assert dense_size(None, gsd, False, 0.10, 1600)[0] == 800  # a 10 cm grid: 5 cm per dense pixel
    assert dense_size(None, gsd, False, 1.0, 1600)[0] == 400  # never below 400 px: the stereo needs texture
    assert "at least 400 px" in dense_size(None, gsd, False, 1.0, 1600)[1]["reason"]
    size, record = dense_size(3000, gsd, False, 0.05, 1600)
    assert size == 3000 and record["reason"] == "--dense-size 3000"
    assert dense_size(5000, gsd, False, 0.05, 1600) == (4000, {"px": 4000, "photos_px": 4000, "grid_m": 0.05,
                                                              "points_per_cell_side": 2,
                                                              "reason": "--dense-size 5000, at most the photos' "
                                                                        "4000 px"})  # fmt: skip
    size, record = dense_size(None, {"per_pixel": 1.0, "image_size": 4000}, True, 0.05, 1600)
    assert size == 1600 and "not to scale" in record["reason"]


def test_the_record_says_when_the_workspace_size_was_kept():
    _, record = dense_size(None, {"per_pixel": 0.0101, "image_size": 4000}, False, 0.05, 1600)
    assert kept(record, record["px"]) is record
    moved = kept(record, 1600)
    assert moved["px"] == 1600 and moved["reason"].endswith("the workspace's 1600 px kept (within 5 %: a new "
                                                            "georeference of the same model, no new stereo)")
