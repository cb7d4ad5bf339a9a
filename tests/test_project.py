"""Depth-aware projection of 2D labels onto the cloud, on a jobsite built in code (test_project_scene.py).

The cloud holds, like a photogrammetric one, only surface points seen by at least two of the 21
cameras (9 straight down, 12 oblique); labels and depth maps are rendered exactly by ray casting.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from debris_twin.cli import main as cli
from debris_twin.errors import InputError
from debris_twin.io.cameras import Camera, View, read_model, write_model
from debris_twin.io.plyio import GeoOrigin, PointCloud, make_points, read_ply, write_ply
from debris_twin.stages.project import project_cloud, project_labels, read_depth_map


def _load_scene():
    name = "project_scene"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("test_project_scene.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up while it is created
        spec.loader.exec_module(module)
    return sys.modules[name]


sc = _load_scene()
PINHOLE = Camera("SIMPLE_PINHOLE", 320, 240, (260.0, 160.0, 120.0))
OPENCV = Camera("OPENCV", 320, 240, (260.0, 262.0, 161.0, 119.0, -0.25, 0.06, 0.002, -0.002))


class Site:
    def __init__(self, camera: Camera, n: int = 50000) -> None:
        self.scene = sc.jobsite()
        self.views = sc.survey(camera)
        xyz, cls = self.scene.sample(n, seed=0)
        visible = np.array([self.scene.visible(v, xyz)[1] for v in self.views])
        keep = visible.sum(axis=0) >= 2
        self.xyz, self.cls, self.visible = xyz[keep], cls[keep], visible[:, keep]
        self.labels, self.depth = {}, {}
        # Points hidden in some view behind a surface of another class: where plain projection errs.
        self.shadowed = np.zeros(len(self.xyz), dtype=bool)
        for k, view in enumerate(self.views):
            self.labels[view.stem], self.depth[view.stem] = self.scene.render(view)
            uv, _ = view.project(self.xyz)
            inside, _ = self.scene.visible(view, self.xyz)
            hidden = np.flatnonzero(inside & ~self.visible[k])
            seen_as = self.labels[view.stem][uv[hidden, 1].astype(int), uv[hidden, 0].astype(int)]
            self.shadowed[hidden[seen_as != self.cls[hidden]]] = True
        x, y = self.xyz[:, 0], self.xyz[:, 1]
        self.under_canopy = (self.cls == 3) & (np.abs(x - 2.5) < 1.6) & (np.abs(y - 2.5) < 1.6)

    def accuracy(self, labels: np.ndarray, mask: np.ndarray | None = None) -> float:
        right = labels == self.cls
        return float(right.mean() if mask is None else right[mask].mean())


@pytest.fixture(scope="module")
def site() -> Site:
    return Site(PINHOLE)


@pytest.fixture(scope="module")
def zbuffer(site):
    return project_labels(site.xyz, site.views, site.labels)


@pytest.fixture(scope="module")
def site_dir(site, tmp_path_factory):
    """The site on disk as the CLI reads it: cloud.ply, a binary COLMAP model and label PNGs."""
    root = tmp_path_factory.mktemp("site")
    grey = np.full(len(site.xyz), 128, dtype=np.uint8)
    points = make_points(site.xyz, red=grey, green=grey, blue=grey, truth=site.cls)
    write_ply(root / "cloud.ply", PointCloud(points, GeoOrigin(lat=46.8, lon=-92.1, alt=180.0)))
    write_model(site.views, root / "sparse")
    (root / "labels").mkdir()
    for stem, image in site.labels.items():
        Image.fromarray(image).save(root / "labels" / f"{stem}.png")
    return root


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# --- depth-aware labelling -------------------------------------------------------------------------


def test_zbuffer_labels_at_least_98_percent_and_leaves_nothing_visible_unlabelled(site, zbuffer):
    assert site.accuracy(zbuffer.labels) >= 0.985  # measured 0.991
    assert site.accuracy(zbuffer.labels, site.cls > 0) >= 0.94  # debris points alone: 0.952
    unseen = zbuffer.n_views == 0
    true_views = site.visible.sum(axis=0)
    # Every point of the cloud is seen by two cameras or more (measured: none left unlabelled); a
    # point in a narrow gap might be taken for hidden in its only two views, never in three or more.
    assert unseen.sum() <= 2
    assert not (unseen & (true_views >= 3)).any()
    assert zbuffer.labels.dtype == np.uint8 and zbuffer.n_views.dtype == np.uint16
    assert zbuffer.confidence.dtype == np.float32
    assert 0.0 <= zbuffer.confidence.min() and zbuffer.confidence.max() <= 1.0
    right = zbuffer.labels == site.cls
    assert zbuffer.confidence[right].mean() > zbuffer.confidence[~right].mean() + 0.2
    assert set(np.unique(zbuffer.labels)) == {0, 1, 2, 3, 4, 5}


def test_visibility_per_view_matches_ray_casting(site):
    precision, recall = [], []
    for k in (4, 9, 14):  # nadir centre, two oblique
        counted = project_labels(site.xyz, [site.views[k]], site.labels).n_views > 0
        truth = site.visible[k]
        precision.append((counted & truth).sum() / counted.sum())
        recall.append((counted & truth).sum() / truth.sum())
    # The patch's tolerance lets a few points just behind thin objects through; the edges of
    # nearer surfaces hide a few visible ones. Measured precision 0.89-0.91, recall 0.95-0.99.
    assert min(precision) >= 0.85 and min(recall) >= 0.93


def test_plain_projection_is_measurably_worse_on_shadowed_points(site, zbuffer):
    naive = project_labels(site.xyz, site.views, site.labels, occlusion="none")
    assert site.shadowed.sum() > 5000  # the scene really has occlusions
    depth_aware = site.accuracy(zbuffer.labels, site.shadowed)  # measured 0.965
    plain = site.accuracy(naive.labels, site.shadowed)  # measured 0.916
    assert depth_aware - plain >= 0.03
    # Debris points suffer most (measured 0.952 against 0.787): from above, the canopy's label
    # falls on the pipe under it, and the container's on the girder beside it.
    assert site.accuracy(zbuffer.labels, site.cls > 0) - site.accuracy(naive.labels, site.cls > 0) >= 0.1
    assert site.accuracy(zbuffer.labels, site.under_canopy) >= 0.85  # measured 0.905
    assert site.accuracy(naive.labels, site.under_canopy) <= 0.4  # measured 0.22
    assert (naive.n_views >= zbuffer.n_views).all()


def test_patch_size_follows_point_density(site):
    dense = project_labels(site.xyz, site.views[:1], site.labels)
    sparse = project_labels(site.xyz[::4], site.views[:1], site.labels)
    # A quarter of the points doubles their spacing, so the patch grows about twofold.
    p_dense, p_sparse = dense.patch_px[site.views[0].name], sparse.patch_px[site.views[0].name]
    assert p_dense >= 2 and 1.5 * p_dense <= p_sparse <= 2.5 * p_dense
    fixed = project_labels(site.xyz, site.views[:1], site.labels, patch=5)
    assert fixed.patch_px[site.views[0].name] == 5


@pytest.mark.parametrize("camera", [PINHOLE, OPENCV], ids=["pinhole", "opencv"])
def test_frustum_culling_of_point_columns_drops_no_point_in_view(site, camera, monkeypatch):
    from debris_twin.stages import project, project_geometry

    monkeypatch.setattr(project_geometry, "TILE_POINTS", 200)  # a fine grid: many columns at the image edges
    cloud = project._TiledCloud(site.xyz)
    culled_some = False
    for view in sc.survey(camera):
        view_idx, _, _, _ = cloud.project(view)
        selected = cloud.select(view)
        culled_some |= selected is not None and len(selected) < len(site.xyz)
        uv, z = view.project(site.xyz[cloud.order])
        inside = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
        assert np.array_equal(np.sort(view_idx), np.flatnonzero(inside))
    assert culled_some


def test_non_finite_points_are_left_unlabelled(site):
    xyz = site.xyz[:3000].copy()
    xyz[::100] = np.nan
    result = project_labels(xyz, site.views, site.labels)
    assert (result.n_views[::100] == 0).all() and (result.labels[::100] == 0).all()
    assert (result.n_views[1::100] > 0).all()


def test_dense_depth_maps_from_npy_and_colmap_bin_agree(site, tmp_path):
    npy, colmap = tmp_path / "npy", tmp_path / "colmap"
    npy.mkdir()
    colmap.mkdir()
    for view in site.views:
        depth = site.depth[view.stem]
        np.save(npy / f"{view.stem}.npy", depth)
        pycolmap.DepthMap.from_array(depth, 0.0, float(depth.max())).write(str(colmap / f"{view.name}.geometric.bin"))
    first = site.views[0]
    assert np.array_equal(read_depth_map(colmap / f"{first.name}.geometric.bin"), site.depth[first.stem])
    from_npy = project_labels(site.xyz, site.views, site.labels, occlusion="depthmaps", depthmaps=npy)
    from_bin = project_labels(site.xyz, site.views, site.labels, occlusion="depthmaps", depthmaps=colmap)
    assert np.array_equal(from_npy.labels, from_bin.labels)
    assert np.array_equal(from_npy.n_views, from_bin.n_views)
    assert site.accuracy(from_npy.labels) >= 0.99  # measured 0.9955 with exact depth
    assert site.accuracy(from_npy.labels, site.under_canopy) >= 0.95  # measured 0.976


def test_depth_maps_at_another_resolution_are_sampled_at_the_scaled_pixel(site):
    half = {stem: d[::2, ::2] for stem, d in site.depth.items()}
    result = project_labels(site.xyz, site.views, site.labels, occlusion="depthmaps", depthmaps=half)
    assert site.accuracy(result.labels) >= 0.985


def test_saved_depth_maps_are_the_zbuffer_and_feed_the_depthmaps_mode(site, tmp_path):
    out = tmp_path / "depth"
    project_labels(site.xyz, site.views, site.labels, save_depth=out)
    saved = sorted(p.name for p in out.iterdir())
    assert saved == sorted(f"{v.stem}.npy" for v in site.views)  # nothing left half-written
    view = site.views[4]
    depth = np.load(out / f"{view.stem}.npy")
    assert depth.dtype == np.float32 and depth.shape == (240, 320)
    truth = site.depth[view.stem]
    both = (depth > 0) & (truth > 0)
    # Default 2-pixel patches hold 1.6 of these randomly strewn points on average: a fifth are empty.
    assert 0.7 < both.mean() / (truth > 0).mean() < 0.9
    # The nearest point of a patch is at most a patch's slope nearer than the surface at a pixel.
    assert np.median(np.abs(depth[both] - truth[both]) / truth[both]) < 0.01
    again = project_labels(site.xyz, site.views, site.labels, occlusion="depthmaps", depthmaps=out)
    assert site.accuracy(again.labels) >= 0.98


# --- cameras: distortion and COLMAP models ---------------------------------------------------------

MODELS = {
    "SIMPLE_PINHOLE": (300.0, 160.0, 120.0),
    "PINHOLE": (300.0, 310.0, 160.0, 120.0),
    "SIMPLE_RADIAL": (300.0, 160.0, 120.0, -0.1),
    "RADIAL": (300.0, 160.0, 120.0, -0.1, 0.02),
    "OPENCV": (300.0, 310.0, 160.0, 120.0, -0.1, 0.02, 0.001, -0.002),
    "FULL_OPENCV": (300.0, 310.0, 160.0, 120.0, -0.1, 0.02, 0.001, -0.002, 0.01, 0.05, 0.01, 0.001),
}


@pytest.mark.parametrize("model", MODELS)
def test_camera_models_project_like_colmap_and_invert(model):
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-0.5, 0.5, 500), rng.uniform(-0.4, 0.4, 500), np.ones(500)])
    points *= rng.uniform(1, 30, (500, 1))
    ours = Camera(model, 320, 240, MODELS[model])
    theirs = pycolmap.Camera(model=model, width=320, height=240, params=list(MODELS[model]))
    uv = ours.img_from_cam(points)
    assert np.abs(uv - theirs.img_from_cam(points)).max() < 1e-9
    rays = ours.cam_from_img(uv)
    assert np.abs(rays[:, :2] - points[:, :2] / points[:, 2:]).max() < 1e-9


def test_points_past_the_distortion_fold_are_not_projected():
    # With k1 < 0, r (1 + k1 r^2) peaks at r = 1/sqrt(3 |k1|) and then folds back into the image.
    camera = Camera("SIMPLE_RADIAL", 320, 240, (100.0, 160.0, 120.0, -0.3))
    assert np.isclose(camera.max_radius2, 1 / 0.9, rtol=1e-3)
    far_out = np.array([[2.0, 0.0, 1.0]])  # r = 2 would land at r_d = 2 (1 - 1.2) = -0.4: inside
    assert np.isnan(camera.img_from_cam(far_out)).all()
    assert np.isfinite(camera.img_from_cam(np.array([[0.5, 0.0, 1.0]]))).all()


@pytest.fixture(scope="module")
def distorted_site() -> Site:
    return Site(OPENCV)


def test_lens_distortion_is_handled(distorted_site):
    site = distorted_site
    with_model = project_labels(site.xyz, site.views, site.labels)
    pinhole = Camera("PINHOLE", 320, 240, OPENCV.params[:4])
    ignored = [View(v.name, pinhole, v.R, v.t) for v in site.views]
    without = project_labels(site.xyz, ignored, site.labels)
    assert site.accuracy(with_model.labels) >= 0.985  # measured 0.9925
    assert site.accuracy(with_model.labels, site.cls > 0) >= 0.95  # measured 0.970
    # Ignoring k1 = -0.25 misplaces labels by tens of pixels towards the corners: debris 0.644.
    assert site.accuracy(with_model.labels, site.cls > 0) - site.accuracy(without.labels, site.cls > 0) >= 0.15


@pytest.mark.parametrize("text", [False, True], ids=["binary", "text"])
def test_colmap_model_round_trip_gives_the_same_labels(distorted_site, tmp_path, text):
    site = distorted_site
    write_model(site.views, tmp_path / "sparse", text=text)
    assert (tmp_path / "sparse" / ("images.txt" if text else "images.bin")).is_file()
    views = read_model(tmp_path / "sparse")
    assert [v.name for v in views] == sorted(v.name for v in site.views)
    by_name = {v.name: v for v in site.views}
    for view in views:
        assert view.camera == OPENCV
        assert np.allclose(view.R, by_name[view.name].R, atol=1e-12)
        assert np.allclose(view.t, by_name[view.name].t, atol=1e-9)
    in_memory = project_labels(site.xyz, site.views, site.labels)
    through_model = project_labels(site.xyz, views, site.labels)
    assert np.array_equal(in_memory.labels, through_model.labels)
    assert np.array_equal(in_memory.n_views, through_model.n_views)
    assert np.allclose(in_memory.confidence, through_model.confidence)


# --- fusion with probabilities ---------------------------------------------------------------------


def _flat_ground(n_views: int = 3):
    rng = np.random.default_rng(5)
    xyz = np.column_stack([rng.uniform(-2, 2, 2000), rng.uniform(-1.5, 1.5, 2000), np.zeros(2000)])
    views = []
    for k in range(n_views):
        R, t = sc.look_at((0.2 * k, 0.0, 10.0), (0.2 * k, 0.0, 0.0), up=(0.0, 1.0, 0.0))
        views.append(View(f"v{k}.jpg", PINHOLE, R, t))
    return xyz, views


def _probs(winner: int, p: float, n_classes: int = 6) -> np.ndarray:
    probs = np.full((n_classes, 240, 320), (1 - p) / (n_classes - 1), dtype=np.float16)
    probs[winner] = p
    return probs


def test_probabilities_outweigh_a_majority_of_unsure_views():
    xyz, views = _flat_ground()
    # Two views lean to plywood (0.4), one is sure of a portable toilet (0.99).
    labels = {"v0": np.full((240, 320), 4, np.uint8), "v1": np.full((240, 320), 4, np.uint8)}
    labels["v2"] = np.full((240, 320), 2, np.uint8)
    probs = {"v0": _probs(4, 0.4), "v1": _probs(4, 0.4), "v2": _probs(2, 0.99)}
    votes = project_labels(xyz, views, labels)
    fused = project_labels(xyz, views, labels, probs=probs)
    seen = votes.n_views == 3
    assert seen.mean() > 0.5
    assert (votes.labels[seen] == 4).all() and np.allclose(votes.confidence[seen], 2 / 3)
    assert (fused.labels[seen] == 2).all()
    # Posterior of the toilet: 0.12^2 * 0.99 against 0.4^2 * 0.002 and the rest.
    expected = 0.12**2 * 0.99 / (0.12**2 * 0.99 + 0.4**2 * 0.002 + 4 * 0.12**2 * 0.002)
    assert np.allclose(fused.confidence[seen], expected, rtol=0.02)
    assert fused.warnings == []


def test_probability_files_with_class_ids_and_views_without_probabilities(tmp_path):
    xyz, views = _flat_ground()
    labels = {"v0": np.full((240, 320), 4, np.uint8), "v1": np.full((240, 320), 4, np.uint8)}
    labels["v2"] = np.full((240, 320), 2, np.uint8)
    probdir = tmp_path / "probs"
    probdir.mkdir()
    # Only two channels in the file: the classes it leaves out get the floor probability.
    two = np.stack([np.full((240, 320), 0.05), np.full((240, 320), 0.95)]).astype(np.float16)
    np.savez_compressed(probdir / "v2.npz", probs=two, class_ids=np.array([0, 2]))
    fused = project_labels(xyz, views, labels, probs=probdir)
    seen = fused.n_views == 3
    # v0, v1 count as hard labels: 0.9 on plywood, 0.02 elsewhere; v2 is sure of the toilet.
    # plywood: 0.9^2 * 1e-4; toilet: 0.02^2 * 0.95, which wins.
    assert (fused.labels[seen] == 2).all()
    assert len(fused.warnings) == 1 and "2 views have no probabilities" in fused.warnings[0]
    assert "v0.jpg" in fused.warnings[0] and "v1.jpg" in fused.warnings[0]


def test_probabilities_reproduce_the_labels_on_the_site(site):
    rng = np.random.default_rng(9)
    probs = {}
    for stem, image in site.labels.items():
        # Soft, slightly noisy probabilities whose argmax is the exact label.
        p = rng.uniform(0.0, 0.1, (6, *image.shape)).astype(np.float32)
        np.put_along_axis(p, image[None].astype(np.int64), 0.7, axis=0)
        probs[stem] = (p / p.sum(axis=0)).astype(np.float16)
    fused = project_labels(site.xyz, site.views, site.labels, probs=probs)
    assert site.accuracy(fused.labels) >= 0.985
    assert np.median(fused.confidence) > 0.99  # many views agree


def test_threads_give_the_same_result_as_one(site, zbuffer):
    rng = np.random.default_rng(4)
    probs = {stem: rng.dirichlet(np.ones(6), image.shape).transpose(2, 0, 1).astype(np.float16)
             for stem, image in site.labels.items()}  # fmt: skip
    for kwargs, reference in (({}, zbuffer), ({"probs": probs}, None)):
        one = project_labels(site.xyz, site.views, site.labels, workers=1, **kwargs)
        three = project_labels(site.xyz, site.views, site.labels, workers=3, **kwargs)
        for got in (one, three) if reference is not None else (three,):
            ref = reference or one
            assert np.array_equal(got.labels, ref.labels) and np.array_equal(got.n_views, ref.n_views)
            assert np.array_equal(got.confidence, ref.confidence)
            assert got.views_used == ref.views_used and got.patch_px == ref.patch_px


# --- the command and bad input ---------------------------------------------------------------------


def test_command_writes_the_labelled_cloud_with_all_input_properties(site, site_dir, capsys, tmp_path):
    out = tmp_path / "labelled.ply"
    depth = tmp_path / "depth"
    code, stdout, err = _cli(
        capsys, "project", site_dir / "cloud.ply", "--model", site_dir / "sparse",
        "--labels", site_dir / "labels", "-o", out, "--save-depth", depth,
    )  # fmt: skip
    assert code == 0, err
    assert err == ""
    assert "21 of 21 views" in stdout
    cloud = read_ply(out)
    assert cloud.names == ("x", "y", "z", "red", "green", "blue", "truth", "class", "confidence", "n_views")
    assert cloud.points.dtype["class"] == np.uint8
    assert cloud.points.dtype["confidence"] == np.float32
    assert cloud.points.dtype["n_views"] == np.uint16
    assert cloud.geo == GeoOrigin(lat=46.8, lon=-92.1, alt=180.0)
    assert cloud.meta["stage"] == "project" and cloud.meta["project"]["occlusion"] == "zbuffer"
    assert np.array_equal(cloud.xyz, site.xyz)
    assert (cloud.points["class"] == cloud.points["truth"]).mean() >= 0.985
    assert len(list(depth.glob("*.npy"))) == 21


def test_missing_label_images_are_skipped_with_a_warning_naming_them(site, site_dir, capsys, tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    for view in site.views[2:]:
        (labels / f"{view.stem}.png").write_bytes((site_dir / "labels" / f"{view.stem}.png").read_bytes())
    out = tmp_path / "labelled.ply"
    code, stdout, err = _cli(
        capsys, "project", site_dir / "cloud.ply", "--model", site_dir / "sparse", "--labels", labels, "-o", out
    )
    assert code == 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "warning" in lines[0]
    assert "2 of 21 views" in lines[0]
    assert site.views[0].name in lines[0] and site.views[1].name in lines[0]
    assert "19 of 21 views" in stdout
    assert (read_ply(out).points["class"] == site.cls).mean() >= 0.98


def _bad_run(capsys, site_dir, tmp_path, *extra: str, labels: Path | None = None, model: Path | None = None):
    code, _, err = _cli(
        capsys, "project", site_dir / "cloud.ply", "--model", model or site_dir / "sparse",
        "--labels", labels or site_dir / "labels", "-o", tmp_path / "out.ply", *extra,
    )  # fmt: skip
    assert code == 2
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out.ply").exists()
    return err


def _labels_copy(site_dir: Path, tmp_path: Path) -> Path:
    labels = tmp_path / "labels"
    labels.mkdir()
    for png in (site_dir / "labels").iterdir():
        (labels / png.name).write_bytes(png.read_bytes())
    return labels


def test_label_image_of_the_wrong_size_is_an_error_naming_it(site_dir, capsys, tmp_path):
    labels = _labels_copy(site_dir, tmp_path)
    Image.fromarray(np.zeros((120, 160), np.uint8)).save(labels / "oblique_03.png")
    err = _bad_run(capsys, site_dir, tmp_path, labels=labels)
    assert "oblique_03.png" in err and "160x120" in err and "320x240" in err


def test_class_ids_outside_the_table_are_an_error(site_dir, capsys, tmp_path):
    labels = _labels_copy(site_dir, tmp_path)
    image = np.asarray(Image.open(labels / "nadir_11.png")).copy()
    image[10:20, 10:20] = 7
    image[30, 30] = 200
    Image.fromarray(image).save(labels / "nadir_11.png")
    err = _bad_run(capsys, site_dir, tmp_path, labels=labels)
    assert "nadir_11.png" in err and "class ids 7, 200" in err and "classes.toml" in err


def test_a_custom_class_table_decides_which_ids_are_valid(site_dir, capsys, tmp_path):
    table = tmp_path / "classes.toml"
    table.write_text('[[class]]\nid = 0\nname = "background"\n')
    err = _bad_run(capsys, site_dir, tmp_path, "--classes", table)
    assert "are not in the class table" in err and str(table) in err


def test_colour_label_image_is_an_error(site_dir, capsys, tmp_path):
    labels = _labels_copy(site_dir, tmp_path)
    Image.fromarray(np.zeros((240, 320, 3), np.uint8)).save(labels / "nadir_00.png")
    err = _bad_run(capsys, site_dir, tmp_path, labels=labels)
    assert "nadir_00.png" in err and "single-channel" in err


def test_model_without_registered_images_is_an_error(site_dir, capsys, tmp_path):
    model = tmp_path / "empty"
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[260, 260, 160, 120])
    rec.add_camera_with_trivial_rig(camera)
    model.mkdir()
    rec.write_binary(str(model))
    err = _bad_run(capsys, site_dir, tmp_path, model=model)
    assert "no registered images" in err and str(model) in err


def test_missing_or_broken_model_is_an_error(site_dir, capsys, tmp_path):
    err = _bad_run(capsys, site_dir, tmp_path, model=tmp_path / "nowhere")
    assert "no such COLMAP model directory" in err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "cameras.bin").write_bytes(b"\x01")
    (broken / "images.bin").write_bytes(b"\x02")
    err = _bad_run(capsys, site_dir, tmp_path, model=broken)
    assert str(broken) in err and "COLMAP model" in err


def test_unsupported_camera_model_is_an_error(site_dir, capsys, tmp_path):
    model = tmp_path / "fisheye"
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="OPENCV_FISHEYE", width=320, height=240, params=[260, 260, 160, 120, 0, 0, 0, 0], camera_id=1
        )
    )
    rec.add_image_with_trivial_frame(pycolmap.Image(name="nadir_00.jpg", camera_id=1, image_id=1), pycolmap.Rigid3d())
    model.mkdir()
    rec.write_text(str(model))
    err = _bad_run(capsys, site_dir, tmp_path, model=model)
    assert "OPENCV_FISHEYE is not supported" in err


def test_no_label_image_for_any_view_is_an_error(site_dir, capsys, tmp_path):
    empty = tmp_path / "nolabels"
    empty.mkdir()
    err = _bad_run(capsys, site_dir, tmp_path, labels=empty)
    assert "none of the 21 views has a label image" in err


def test_depthmaps_options_must_go_together(site_dir, capsys, tmp_path):
    err = _bad_run(capsys, site_dir, tmp_path, "--occlusion", "depthmaps")
    assert "--depthmaps DIR" in err
    err = _bad_run(capsys, site_dir, tmp_path, "--occlusion", "none", "--depthmaps", tmp_path)
    assert "only used with --occlusion depthmaps" in err


def test_bad_depth_map_and_probability_files_are_errors(site_dir, capsys, tmp_path):
    depth = tmp_path / "depth"
    depth.mkdir()
    (depth / "nadir_00.jpg.geometric.bin").write_bytes(b"320&240&1&" + b"\x00" * 100)
    err = _bad_run(capsys, site_dir, tmp_path, "--depthmaps", depth)
    assert "nadir_00.jpg.geometric.bin" in err and "320x240 depth map needs" in err
    probs = tmp_path / "probs"
    probs.mkdir()
    np.savez(probs / "nadir_00.npz", np.zeros((4, 240, 320), np.float16))
    err = _bad_run(capsys, site_dir, tmp_path, "--probs", probs)
    assert "nadir_00.npz" in err and "4 probability channels" in err


def test_depth_map_of_another_aspect_is_an_error(site):
    squashed = {stem: d[:, ::2] for stem, d in site.depth.items()}
    with pytest.raises(InputError, match="depth map is 160x240, not a scaled 320x240"):
        project_labels(site.xyz, site.views, site.labels, occlusion="depthmaps", depthmaps=squashed)


def test_label_files_are_found_by_relative_path_or_by_stem(tmp_path):
    xyz, views = _flat_ground(2)
    views = [View(f"flight1/{v.name}", v.camera, v.R, v.t) for v in views]
    (tmp_path / "flight1").mkdir()
    Image.fromarray(np.full((240, 320), 4, np.uint8)).save(tmp_path / "flight1" / "v0.png")
    Image.fromarray(np.full((240, 320), 4, np.uint8)).save(tmp_path / "v1.png")
    Image.fromarray(np.full((240, 320), 2, np.uint8)).save(tmp_path / "flight1" / "v1.png")  # preferred
    result = project_labels(xyz, views, tmp_path)
    assert result.views_used == ["flight1/v0.jpg", "flight1/v1.jpg"] and not result.skipped
    both = result.n_views == 2
    assert both.any() and np.allclose(result.confidence[both], 0.5)  # one vote each for 2 and 4


def test_library_rejects_bad_arguments(site):
    with pytest.raises(InputError, match="occlusion must be one of"):
        project_labels(site.xyz, site.views, site.labels, occlusion="raytrace")
    with pytest.raises(InputError, match="no views"):
        project_labels(site.xyz, [], site.labels)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        project_labels(site.xyz[:, :2], site.views, site.labels)
    with pytest.raises(InputError, match="no such labels directory"):
        project_labels(site.xyz, site.views, "/nonexistent/labels")


def test_project_cloud_keeps_properties_and_replaces_old_labels(site):
    old = {"class": np.full(500, 9, np.uint8)}
    points = make_points(site.xyz[:500], intensity=np.arange(500, dtype=np.float32), **old)
    cloud = PointCloud(points, meta={"stage": "reconstruct", "note": "kept"})
    out, projection = project_cloud(cloud, site.views, site.labels)
    assert out.names == ("x", "y", "z", "intensity", "class", "confidence", "n_views")
    assert np.array_equal(out.points["intensity"], np.arange(500, dtype=np.float32))
    assert np.array_equal(out.points["class"], projection.labels) and (out.points["class"] != 9).all()
    assert out.meta["note"] == "kept" and out.meta["stage"] == "project"
    assert cloud.meta["stage"] == "reconstruct"  # the input cloud is left alone
