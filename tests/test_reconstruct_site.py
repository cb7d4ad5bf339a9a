"""Reconstruction of the shipped rendered jobsite (scenes/demo: 30 views of 800 x 600, 2.8 cm GSD, GPS
with 0.5 m noise per axis in geo.txt), checked against its true cameras and surfaces.

Ground control points are made the way a surveyor's targets are: true ground positions, seen where
the true cameras see them. With them the camera centres and scale meet the tight bounds; with the
noisy GPS alone they cannot (30 fixes with 0.5 m noise over a 30 m site fix the scale to about 1 %),
so that case is checked against what its GPS allows.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from debris_twin.geo.georef import LocalFrame, umeyama
from debris_twin.io.cameras import read_model
from debris_twin.io.plyio import read_ply
from debris_twin.stages.mvs import read_colmap_array
from debris_twin.stages.reconstruct import ReconstructOptions, reconstruct, with_options

SITE = Path(__file__).resolve().parents[1] / "scenes" / "demo"
GSD = 0.028
pytestmark = pytest.mark.skipif(not (SITE / "images").is_dir() or not (SITE / "truth" / "cameras").is_dir(),
                                reason="scenes/demo is not rendered here")  # fmt: skip


def _gcp_list(path: Path, truth_views, truth) -> int:
    """Six ground targets spread over the site, each observed in every true view that sees it unoccluded."""
    frame = LocalFrame.from_geo_origin(truth.geo)
    xyz, cls = truth.xyz, np.asarray(truth.points["class"])
    ground = np.flatnonzero(cls == 0)
    tree = cKDTree(xyz[:, :2])
    lines, n_points = ["EPSG:4326"], 0
    for target in [(-9, -7), (9, -7), (-9, 7), (9, 7), (0, 0), (0, 8)]:
        order = ground[np.argsort(np.linalg.norm(xyz[ground, :2] - target, axis=1))]
        for i in order[:200]:
            around = tree.query_ball_point(xyz[i, :2], 1.5)
            if np.all(xyz[around, 2] < xyz[i, 2] + 0.2):  # open ground, nothing standing over it
                break
        else:
            continue
        p = xyz[i]
        lat, lon, alt = frame.geodetic_from_enu(p[None])
        seen = 0
        for v in truth_views:
            uv, z = v.project(np.vstack([p, xyz]))
            u0, d0 = uv[0], z[0]
            if not (np.isfinite(u0).all() and 20 < u0[0] < v.camera.width - 20 and 20 < u0[1] < v.camera.height - 20):
                continue
            near = np.linalg.norm(uv[1:] - u0, axis=1) < 3
            if np.any(z[1:][near] < d0 - 0.2):
                continue  # something is in front of it in this view
            lines.append(f"{lon[0]:.10f} {lat[0]:.10f} {alt[0]:.4f} {u0[0]:.3f} {u0[1]:.3f} {v.name} t{n_points}")
            seen += 1
        n_points += seen >= 2
    path.write_text("\n".join(lines) + "\n")
    return n_points


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("site")
    truth = read_ply(SITE / "truth" / "cloud.ply")
    truth_views = read_model(SITE / "truth" / "cameras")
    assert _gcp_list(tmp / "gcp_list.txt", truth_views, truth) >= 5
    options = with_options(ReconstructOptions(), geo=str(SITE / "geo.txt"), gcp=str(tmp / "gcp_list.txt"))
    result = reconstruct(SITE / "images", tmp / "work", options)
    return tmp, truth, truth_views, result


def _in_truth_frame(points, ours_geo, truth_geo):
    return LocalFrame.from_geo_origin(truth_geo).enu_from_geodetic(
        *LocalFrame.from_geo_origin(ours_geo).geodetic_from_enu(points)
    )


def _centres(work: Path, geo, truth_views, truth):
    ours = {v.name: v.center for v in read_model(work / "sparse")}
    names = [v.name for v in truth_views]
    T = np.array([v.center for v in truth_views])
    ours_c = _in_truth_frame(np.array([ours[n] for n in names]), geo, truth.geo)
    i, j = np.triu_indices(len(names), 1)
    dT, dO = np.linalg.norm(T[i] - T[j], axis=1), np.linalg.norm(ours_c[i] - ours_c[j], axis=1)
    return np.linalg.norm(ours_c - T, axis=1), float(np.sum(dO * dT) / np.sum(dT * dT))


def test_all_views_registered(site):
    _, _, truth_views, result = site
    assert result.registered == sorted(v.name for v in truth_views)
    assert result.report["camera"]["focal_prior_px"] == pytest.approx(533.333, abs=1e-3)  # 24 mm equivalent


def test_control_points_put_cameras_within_10cm(site):
    tmp, truth, truth_views, result = site
    g = result.report["georef"]
    assert g["source"] == "gcp" and g["rms_m"] < 0.05
    err, scale = _centres(tmp / "work", result.geo, truth_views, truth)
    assert err.max() < 0.1, err
    assert abs(scale - 1) < 0.005, scale


def test_dense_points_on_true_surfaces(site):
    tmp, truth, _, result = site
    cloud = read_ply(tmp / "work" / "dense" / "fused.ply")
    P = _in_truth_frame(cloud.xyz, cloud.geo, truth.geo)
    Q, cls = truth.xyz, np.asarray(truth.points["class"])
    tree = cKDTree(Q)
    d, idx = tree.query(P, k=8)
    # Distance to the true surface: to the plane through the nearest true points (they are 16 px apart).
    nb = Q[idx]
    c = nb.mean(axis=1)
    normal = np.linalg.svd(nb - c[:, None])[2][:, 2]
    dist = np.abs(np.sum((P - c) * normal, axis=1))
    near = d[:, 0] < 0.5
    on_debris = near & (cls[idx[:, 0]] > 0)
    assert near.mean() > 0.95
    assert np.median(dist[near]) < GSD, np.median(dist[near])
    assert np.median(dist[on_debris]) < 2 * GSD, np.median(dist[on_debris])
    # Coverage of the debris surfaces the views see (measured 84 % within 2 GSD, 91 % within 10 cm). What
    # is missing is mostly the two portable toilets (137 of the 211 true points not covered): their walls
    # are 5 and 20 % covered, uniform plastic whose only texture at 2 samples a pixel is render noise, and
    # one stands at the site's corner in 4 views. The other debris is 93 % covered.
    dq, _ = cKDTree(P).query(Q[cls > 0])
    assert np.mean(dq < 2 * GSD) > 0.75, np.mean(dq < 2 * GSD)
    assert np.mean(dq < 0.10) > 0.88, np.mean(dq < 0.10)


def _camera_centres(model: Path) -> dict[str, np.ndarray]:
    return {v.name: v.center for v in read_model(model)}


def test_gps_alone_is_as_good_as_its_noise_and_moves_the_dense_cloud(site):
    tmp, truth, truth_views, gcp_result = site
    copy = tmp / "gps_only"
    shutil.copytree(tmp / "work", copy, symlinks=True)
    result = reconstruct(SITE / "images", copy, with_options(ReconstructOptions(), geo=str(SITE / "geo.txt")))
    stages = result.report["stages"]
    assert stages["mapping"]["skipped"] and result.report["georef"]["source"] == "geo.txt"
    err, scale = _centres(copy, result.geo, truth_views, truth)
    # 0.5 m noise per axis: the fit's residual is about the noise, the centres a fraction of it.
    assert 0.6 < result.report["georef"]["rms_m"] < 1.2
    assert np.median(err) < 0.5, err
    assert abs(scale - 1) < 0.02, scale
    # Only the georeference changed: the dense workspace and cloud were moved into the new frame, not made
    # again. Point for point, the cloud is the control-point run's under the similarity of the two runs'
    # camera centres (each in its own frame), and the dense model's cameras are the new sparse model's.
    assert stages["undistort"]["skipped"] and stages["stereo"]["skipped"] and not stages["fusion"]["skipped"]
    assert stages["fusion"]["seconds"] < 5
    old_c, new_c = _camera_centres(tmp / "work" / "sparse"), _camera_centres(copy / "sparse")
    names = sorted(new_c)
    sim = umeyama(np.array([old_c[n] for n in names]), np.array([new_c[n] for n in names]))
    old_cloud, new_cloud = read_ply(tmp / "work" / "dense" / "fused.ply"), read_ply(copy / "dense" / "fused.ply")
    assert len(new_cloud) == len(old_cloud) == result.report["dense"]["points"]
    assert new_cloud.geo == result.geo and new_cloud.geo != gcp_result.geo
    assert new_cloud.meta["georef"] == "geo.txt" and new_cloud.meta["scale_sigma"] is not None
    moved = np.linalg.norm(sim.apply(old_cloud.xyz) - new_cloud.xyz, axis=1)
    assert moved.max() < 1e-3, moved.max()
    assert np.abs(sim.scale - 1) > 1e-4  # a real change of frame, not the same one
    dense_c = _camera_centres(copy / "dense" / "sparse")
    assert max(np.linalg.norm(dense_c[n] - new_c[n]) for n in names) < 1e-6
    name = names[0] + ".geometric.bin"
    before = read_colmap_array(tmp / "work" / "dense" / "stereo" / "depth_maps" / name)
    after = read_colmap_array(copy / "dense" / "depth_maps" / name)
    valid = before > 0
    assert np.array_equal(valid, after > 0) and np.allclose(after[valid], before[valid] * sim.scale, rtol=1e-6)


def test_fusion_in_tiles_gives_the_same_cloud(site, tmp_path, monkeypatch):
    """Fused in four tiles (a pixel whose point falls outside its tile's box is dropped there), the cloud is
    as dense and as close to the truth as the fusion in one piece, with no point fused twice. Every view of
    the demo sees most of the site, so the planner would not tile it (no tile would load fewer views); the
    plan is given here, and `plan_fusion_tiles` is tested on its own in test_reconstruct_units."""
    from debris_twin.geo.georef import Similarity
    from debris_twin.stages import fusion as rc

    tmp, truth, truth_views, _ = site
    dense = tmp_path / "dense"
    dense.mkdir()
    for part in ("images", "sparse", "stereo"):
        (dense / part).symlink_to(tmp / "work" / "dense" / part, target_is_directory=True)
    whole = read_ply(tmp / "work" / "dense" / "fused.ply")
    centre = np.median(whole.xyz, axis=0)
    names = sorted(v.name for v in truth_views)
    inf = np.inf
    quarters = [rc.FusionTile(np.array([lx, ly, -inf]), np.array([hx, hy, inf]), names)
                for lx, hx in ((-inf, centre[0]), (centre[0], inf)) for ly, hy in ((-inf, centre[1]), (centre[1], inf))]
    planned = []
    plan = rc.FusionPlan(quarters, 0.0, 0.0)
    monkeypatch.setattr(rc, "plan_fusion_tiles", lambda footprints, budget: planned.append(budget) or plan)
    result = rc.fuse(dense, with_options(ReconstructOptions(), fusion_memory_gb=0.3), whole.geo, {},
                      Similarity.identity(), "tiled")  # fmt: skip
    # The planner is asked only when one fusion would not fit: 30 maps of 799 x 599 are 0.43 GB.
    assert planned == [0.3 * 2**30] and result["tiles"] == 4 and result["memory_estimate_gb"] == 0.43
    tiled = read_ply(dense / "fused.ply")
    assert len(tiled) == pytest.approx(len(whole), rel=0.03)
    assert not (dense / ".fusion_tile").exists()
    d, _ = cKDTree(tiled.xyz).query(tiled.xyz, k=2)
    assert np.sum(d[:, 1] < 1e-6) < 1e-4 * len(tiled)  # no point fused twice at a tile edge
    assert min(np.sum((tiled.xyz[:, 0] < centre[0]) == sx) for sx in (True, False)) > 0.2 * len(tiled)
    Q, cls = truth.xyz, np.asarray(truth.points["class"])
    cover = [np.mean(cKDTree(_in_truth_frame(c.xyz, c.geo, truth.geo)).query(Q[cls > 0])[0] < 2 * GSD)
             for c in (whole, tiled)]  # fmt: skip
    assert abs(cover[1] - cover[0]) < 0.02, cover
