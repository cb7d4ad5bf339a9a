"""Edge sources of the CPU stereo: chosen for what the main sources do not see, counted only there, and
held to more agreeing sources there."""

from __future__ import annotations

import numpy as np

from debris_twin.stages.mvs import DenseView, MvsOptions, _Level
from debris_twin.stages.mvs_geometry import consistency_filter
from debris_twin.stages.mvs_sources import edge_sources, seen_by, view_samples

NADIR = np.diag([1.0, -1.0, -1.0])  # camera z down, image rows southward
SIZE, FOCAL, HEIGHT = 100, 100.0, 10.0  # a 100 px view from 10 m sees 10 x 10 m of flat ground


def _view(name: str, x: float, y: float = 0.0) -> DenseView:
    K = np.array([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1.0]])
    center = np.array([x, y, HEIGHT])
    # depth range as load_views leaves it: the sparse depths (the ground, 10 m) widened by near/far factors
    options = MvsOptions()
    return DenseView(name, K, NADIR.copy(), -NADIR @ center, SIZE, SIZE, HEIGHT * options.near_factor,
                     HEIGHT * options.far_factor)  # fmt: skip


def test_samples_lie_on_the_ground_each_view_sees():
    views = [_view("ref", 0.0), _view("east", 6.0)]
    points = view_samples(views[0], MvsOptions())
    assert np.allclose(points[:, 2], 0.0) and np.ptp(points[:, 0]) > 9.0
    seen = seen_by(views, [0, 1], points)
    assert seen[0].all()
    # 6 m east, the other view sees the ground east of x = 1 m: the samples there, and only those.
    assert np.array_equal(seen[1], points[:, 0] >= 1.0)


def test_edge_sources_cover_what_the_main_ones_leave_short():
    views = [_view("ref", 0.0), _view("east_a", 3.0), _view("east_b", 4.0), _view("east_c", 5.0),
             _view("west", -3.0), _view("far", 40.0)]  # fmt: skip
    options = MvsOptions(max_sources=2, edge_sources=2)
    # The two main sources both see the east of the view; its west is seen by fewer than two. The first
    # edge source is the west view; a view seeing nothing of the view is never taken.
    chosen = edge_sources(views, 0, [1, 2], [3, 4, 5], options)
    assert chosen[0] == 4 and 5 not in chosen
    assert edge_sources(views, 0, [1, 2], [3, 4, 5], MvsOptions(max_sources=2, edge_sources=0)) == []
    # What the main sources cover twice already needs nothing more: only the east views offered.
    assert edge_sources(views, 0, [1, 2], [3, 5], options) in ([], [3])


def test_an_edge_source_counts_only_where_fewer_than_the_cost_sources_main_ones_see():
    ref = _view("ref", 0.0)
    ref.n_main = 2
    level = _Level(ref, [_view("a", 3.0), _view("b", 4.0), _view("edge", -3.0)],
                   np.zeros((SIZE, SIZE), np.float32), [np.zeros((SIZE, SIZE), np.float32)] * 3, 2)  # fmt: skip
    main_inside = np.zeros((2, 2), np.int16)
    both = np.array([[True, True], [True, False]])
    one = np.array([[True, False], [False, False]])
    assert np.array_equal(level._counted(0, both, main_inside, 2), both)
    assert np.array_equal(level._counted(1, one, main_inside, 2), one)
    # main_inside is now [[2, 1], [1, 0]]: the edge source counts where it is under 2
    assert np.array_equal(level._counted(2, np.ones((2, 2), bool), main_inside, 2), [[False, True], [True, True]])


def test_where_the_main_sources_fall_short_more_sources_must_agree():
    ref, main = _view("ref", 0.0), _view("main", 2.0)
    edges = [_view("edge_1", -2.0), _view("edge_2", 0.0, 2.0)]
    views = [ref, main, *edges]
    depths = {i: np.full((SIZE, SIZE), HEIGHT, np.float32) for i in range(len(views))}  # flat ground
    ref.sources = [1, 2, 3]
    # All sources main: one agreeing source is enough, and every pixel that any source sees is kept.
    alone = consistency_filter(0, views, depths, MvsOptions(min_consistent=1))
    ref.n_main = 1  # one main source: fewer than the two the cost takes, everywhere in the view
    strict = consistency_filter(0, views, depths, MvsOptions(min_consistent=1, edge_agree=3))
    assert (alone > 0).mean() > 0.95
    # Kept only where the main source and both edge sources see the pixel: x >= -3 m (the main view
    # 2 m east sees from x = -3 m), x <= 3 m (edge_1), and y >= -3 m (edge_2, 2 m north).
    xs = (np.arange(SIZE) + 0.5 - SIZE / 2) / FOCAL * HEIGHT
    ys = -xs  # rows run south
    inside = (xs[None, :] >= -2.9) & (xs[None, :] <= 2.9) & (ys[:, None] >= -2.9)
    outside = (xs[None, :] < -3.1) | (xs[None, :] > 3.1) | (ys[:, None] < -3.1)
    assert (strict[inside] > 0).all() and (strict[outside] == 0).all()
    assert consistency_filter(0, views, depths, MvsOptions(min_consistent=1, edge_agree=2))[outside].any()


def test_a_negative_count_of_edge_sources_is_refused_before_any_photo_is_read(tmp_path, capsys):
    from debris_twin.cli.main import main

    assert main(["reconstruct", str(tmp_path / "photos"), "-o", str(tmp_path / "w"), "--mvs-edge-sources", "-1"]) == 2
    assert "--mvs-edge-sources 0 or more, got 4, 1 and -1" in capsys.readouterr().err
