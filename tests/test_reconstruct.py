"""Reconstruction on real drone images: 8 of the 18 Brighton Beach images (three flight lines), at
800 px for speed, plus two broken files; dense points compared with OpenDroneMap's model.laz.

Brighton Beach has no true camera poses: the checks are what the data gives, the camera centres
against their own GPS fixes (DJI GPS: decimetres between shots), distances between cameras
against GPS distances (scale), and the dense cloud against an independent reconstruction.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from debris_twin.cli import main as cli
from debris_twin.errors import InputError
from debris_twin.geo.georef import LocalFrame, utm_from_geodetic
from debris_twin.io.images import scan_images
from debris_twin.io.plyio import PointCloud, read_ply, write_ply
from debris_twin.stages.mvs import read_colmap_array
from debris_twin.stages.project import read_depth_map
from debris_twin.stages.reconstruct import ReconstructOptions, reconstruct, with_options
from debris_twin.stages.sfm import focal_prior
from debris_twin.synth.cloudcompare import compare_clouds, to_epsg
from sites import brighton_beach

BRIGHTON = brighton_beach()
pytestmark = pytest.mark.skipif(BRIGHTON is None, reason="shared/data/brighton_beach is not here")
SUBSET = ["DJI_0019.JPG", "DJI_0020.JPG", "DJI_0021.JPG", "DJI_0026.JPG", "DJI_0027.JPG", "DJI_0028.JPG",
          "DJI_0032.JPG", "DJI_0033.JPG"]  # fmt: skip
FAST = with_options(ReconstructOptions(), max_image_size=800, dense_size=800)


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    images = tmp_path_factory.mktemp("brighton") / "images"
    images.mkdir()
    for name in SUBSET:
        shutil.copyfile(BRIGHTON / "images" / name, images / name)
    data = (BRIGHTON / "images" / "DJI_0022.JPG").read_bytes()
    (images / "DJI_9998.JPG").write_bytes(data[: len(data) // 3])  # truncated in transit
    (images / "notes.jpg").write_text("not an image")
    work = images.parent / "work"
    result = reconstruct(images, work, FAST)
    return images, work, result


def test_every_image_registered_and_broken_files_listed(survey):
    _, work, result = survey
    assert result.registered == SUBSET
    assert set(result.rejected) == {"DJI_9998.JPG", "notes.jpg"}
    assert "not a readable image" in result.rejected["DJI_9998.JPG"]
    report = json.loads((work / "reconstruction.json").read_text())
    assert report["registered"] == SUBSET
    assert report["rejected"] == result.rejected
    assert report["images"] == {"found": 10, "usable": 8}
    assert report["sfm"]["mean_reprojection_error_px"] < 1.0
    for stage in ("features", "matches", "mapping", "georef", "undistort", "stereo", "fusion"):
        assert report["stages"][stage]["seconds"] >= 0 and report["stages"][stage]["peak_rss_mb"] > 50
    assert report["versions"]["pycolmap"]


def test_camera_centres_match_gps_and_scale(survey):
    images, work, result = survey
    from debris_twin.io.cameras import read_model

    views = {v.name: v for v in read_model(work / "sparse")}
    infos = {im.name: im for im in scan_images(images)[0]}
    frame = LocalFrame.from_geo_origin(result.geo)
    gps = {n: frame.enu_from_geodetic(np.array([infos[n].lat]), np.array([infos[n].lon]),
                                      np.array([infos[n].alt]))[0] for n in SUBSET}  # fmt: skip
    err = np.array([np.linalg.norm(views[n].center - gps[n]) for n in SUBSET])
    assert err.max() < 1.5, err  # consumer GPS; the fit uses every image (no outliers here)
    assert result.report["georef"]["inliers"] == 8
    # Scale: camera-to-camera distances against GPS distances, over 15-70 m baselines.
    names = list(SUBSET)
    d_model = np.array([np.linalg.norm(views[a].center - views[b].center) for a in names for b in names if a < b])
    d_gps = np.array([np.linalg.norm(gps[a] - gps[b]) for a in names for b in names if a < b])
    ratio = np.sum(d_model * d_gps) / np.sum(d_gps * d_gps)
    assert abs(ratio - 1) < 0.01, ratio
    # The origin is near the cameras and stored with the outputs.
    assert abs(result.geo.lat - 46.8426) < 0.001 and abs(result.geo.lon + 91.9944) < 0.001
    origin = json.loads((work / "sparse" / "geo_origin.json").read_text())
    assert origin["geo"]["lat"] == result.geo.lat and origin["unscaled"] is False


def test_focal_length_held_at_exif(survey):
    _, work, result = survey
    infos = scan_images(survey[0])[0]
    f = focal_prior(infos)
    assert f == pytest.approx(20 / 36 * 1600)  # 20 mm equivalent on the 1600 px side
    cam = result.report["sfm"]["cameras"]["1"]
    assert cam["model"] == "RADIAL" and cam["params"][0] == pytest.approx(f)


def test_fused_cloud_format_and_depth_maps(survey):
    _, work, result = survey
    cloud = read_ply(work / "dense" / "fused.ply")
    assert cloud.names == ("x", "y", "z", "red", "green", "blue")
    assert cloud.points.dtype["x"] == np.float64 and cloud.points.dtype["red"] == np.uint8
    assert cloud.geo == result.geo and cloud.meta["unscaled"] is False
    # The GPS fit's scale sigma travels with the cloud, for measure's stated errors.
    assert cloud.meta["scale_sigma"] == result.report["georef"]["scale_sigma"]
    assert 0 < cloud.meta["scale_sigma"] < 0.05
    assert len(cloud) > 30_000
    z = cloud.xyz[:, 2]
    # Cameras fly about 40 m above the park; almost every point is ground, cars, low vegetation.
    assert -45 < np.median(z) < -35
    from debris_twin.io.cameras import read_model

    for view in read_model(work / "dense" / "sparse"):
        depth = read_depth_map(work / "dense" / "depth_maps" / f"{view.name}.geometric.bin")
        assert depth.shape == (view.camera.height, view.camera.width)
        assert 0.1 < np.mean(depth > 0) < 1
        assert 30 < np.median(depth[depth > 0]) < 50
        normals = read_colmap_array(work / "dense" / "stereo" / "normal_maps" / f"{view.name}.geometric.bin")
        assert normals.shape == depth.shape + (3,)
        n = normals[depth > 0]
        assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-3)
        assert np.median(n[:, 2]) < -0.9  # ground faces the (nadir) camera


def test_fusion_gives_the_same_cloud_every_time(survey, tmp_path):
    # On several threads pycolmap's fusion fused the demo's maps to 628,877 points once and 628,934 the next.
    from debris_twin.pipeline.workdir import DenseWorkspace
    from debris_twin.stages.dense import read_frame
    from debris_twin.stages.fusion import fuse

    _, work, result = survey
    dense = tmp_path / "dense"
    shutil.copytree(work / "dense", dense, symlinks=True)
    frame = read_frame(DenseWorkspace(dense).stereo)
    clouds = []
    for fused_from in ("first", "second"):  # another origin each time, so that the second fuses anew
        fuse(dense, FAST, result.geo, {}, frame, fused_from)
        clouds.append(read_ply(DenseWorkspace(dense).fused).xyz)
    assert len(clouds[0]) > 30_000
    assert np.array_equal(clouds[0], clouds[1])


def test_sfm_gives_the_same_model_every_time(survey, tmp_path):
    # Unseeded, the matcher's RANSAC changed a third of the demo's pairs' inliers from run to run, and
    # Ceres on several threads moved the mapped cameras by 2e-4 of the site.
    images, work, first = survey
    again = reconstruct(images, tmp_path / "work", with_options(FAST, dense="off"))
    assert again.registered == first.registered
    before, after = _centres(work / "sparse"), _centres(tmp_path / "work" / "sparse")
    assert before.keys() == after.keys()
    for name, centre in before.items():
        assert np.array_equal(centre, after[name]), name


def test_dense_cloud_against_opendronemap(survey):
    pytest.importorskip("laspy")
    from debris_twin.io.lasio import las_to_cloud

    _, work, result = survey
    ref = las_to_cloud(BRIGHTON / "model.laz")
    assert ref.geo.epsg == 32615 and len(ref) == 940_393
    cloud = read_ply(work / "dense" / "fused.ply")
    ours = to_epsg(cloud.xyz, cloud.geo, 32615)
    reference = to_epsg(ref.xyz, ref.geo, 32615)
    cmp = compare_clouds(ours, reference)
    # Before any alignment: both are placed by the same GPS, so they agree to GPS quality.
    assert np.linalg.norm(cmp.mean_offset[:2]) < 1.0, cmp.mean_offset
    assert abs(cmp.mean_offset[2]) < 1.5, cmp.mean_offset
    assert cmp.median_after < 0.15, cmp.median_after
    assert cmp.icp_rotation_deg < 1.5
    assert cmp.coverage > 0.3


def test_rerun_skips_unchanged_stages(survey):
    images, work, _ = survey
    fused = work / "dense" / "fused.ply"
    before = fused.stat().st_mtime_ns
    result = reconstruct(images, work, FAST)
    assert all(s["skipped"] for s in result.report["stages"].values())
    assert fused.stat().st_mtime_ns == before
    # A fusion setting changes only the fusion. Under a memory budget no tiling can meet, it says so.
    result = reconstruct(images, work, with_options(FAST, fusion_min_pixels=4, fusion_memory_gb=0.01))
    skipped = {k: v["skipped"] for k, v in result.report["stages"].items()}
    assert skipped == {"features": True, "matches": True, "mapping": True, "georef": True, "undistort": True,
                       "stereo": True, "fusion": False}  # fmt: skip
    assert any(w.startswith("fusion needs about") and "over the 0.01 GB allowed" in w for w in result.warnings)
    assert result.report["dense"]["fusion_tiles"] >= 1 and 0 <= result.report["dense"]["fusion_dropped_share"] < 0.01
    n4 = result.report["dense"]["points"]
    result = reconstruct(images, work, FAST)
    n2 = result.report["dense"]["points"]
    assert n2 > n4
    # Undistorting again (its images removed) replaces dense/ with empty stereo folders: the stereo must
    # run again too, not be skipped on its unchanged inputs and leave fusion nothing to fuse.
    shutil.rmtree(work / "dense" / "images")
    result = reconstruct(images, work, FAST)
    skipped = {k: v["skipped"] for k, v in result.report["stages"].items()}
    assert skipped == {"features": True, "matches": True, "mapping": True, "georef": True, "undistort": False,
                       "stereo": False, "fusion": False}  # fmt: skip
    # Within a few points, not to the point (111,500 against 111,475 when this was written).
    assert result.report["dense"]["points"] == pytest.approx(n2, rel=0.005)
    assert len(read_ply(fused)) == result.report["dense"]["points"]


def test_fusion_of_empty_depth_maps_is_an_error(survey, tmp_path):
    from debris_twin.errors import DebrisTwinError
    from debris_twin.geo.georef import Similarity
    from debris_twin.stages.fusion import fuse as _fuse
    from debris_twin.stages.mvs import write_colmap_array

    _, work, _ = survey
    dense = tmp_path / "dense"
    shutil.copytree(work / "dense", dense, symlinks=True)
    for path in (dense / "stereo" / "depth_maps").glob("*.geometric.bin"):
        write_colmap_array(path, np.zeros_like(read_colmap_array(path)))
    with pytest.raises(DebrisTwinError, match=r"depth_maps: stereo fusion found no point"):
        _fuse(dense, FAST, None, {}, Similarity.identity(), "maps never fused")
    assert not (dense / "fused.ply").exists() or (dense / "fused.ply").read_bytes() == (
        work / "dense" / "fused.ply").read_bytes()  # fmt: skip


def test_control_points_override_gps(survey, tmp_path):
    """GCPs made from the reconstruction itself, shifted by a known offset: the aligned cameras move by it."""
    images, work, _ = survey
    import pycolmap

    rec = pycolmap.Reconstruction(str(work / "sparse"))
    frame = LocalFrame.from_geo_origin(json_geo(work))
    shift = np.array([2.0, -1.0, 0.5])
    lines = ["EPSG:32615"]
    pids = sorted((p for p in rec.points3D if rec.points3D[p].track.length() >= 4),
                  key=lambda p: -rec.points3D[p].track.length())  # fmt: skip
    chosen = []
    for pid in pids:
        xyz = rec.points3D[pid].xyz
        if all(np.linalg.norm(xyz[:2] - c[:2]) > 8 for c in chosen):
            chosen.append(xyz)
            lat, lon, h = frame.geodetic_from_enu((xyz + shift)[None])
            e, n = utm_from_geodetic(lat, lon, 15, False)
            for el in rec.points3D[pid].track.elements:
                im = rec.images[el.image_id]
                x, y = im.points2D[el.point2D_idx].xy
                lines.append(f"{e[0]:.3f} {n[0]:.3f} {h[0]:.3f} {x:.2f} {y:.2f} {im.name} gcp{len(chosen)}")
        if len(chosen) == 5:
            break
    assert len(chosen) == 5
    (tmp_path / "gcp_list.txt").write_text("\n".join(lines) + "\n")
    copy = tmp_path / "work"
    shutil.copytree(work, copy, ignore=shutil.ignore_patterns("dense"))
    result = reconstruct(images, copy, with_options(FAST, gcp=str(tmp_path / "gcp_list.txt"), dense="off"))
    g = result.report["georef"]
    assert g["source"] == "gcp" and all(p["inlier"] for p in g["points"].values())
    assert g["rms_m"] < 0.05
    from debris_twin.io.cameras import read_model

    old = {v.name: v.center for v in read_model(work / "sparse")}
    new_frame = LocalFrame.from_geo_origin(result.geo)
    for v in read_model(copy / "sparse"):
        a = np.column_stack(utm_from_geodetic(*frame.geodetic_from_enu(old[v.name][None])[:2], 15, False))
        b = np.column_stack(utm_from_geodetic(*new_frame.geodetic_from_enu(v.center[None])[:2], 15, False))
        assert np.allclose(b - a, shift[:2], atol=0.1), (b - a, v.name)


def json_geo(work: Path):
    from debris_twin.io.plyio import GeoOrigin

    return GeoOrigin(**json.loads((work / "sparse" / "geo_origin.json").read_text())["geo"])


def test_import_reconstruction_georeferences_a_model(survey, tmp_path):
    images, work, result = survey
    code = _main(["import-reconstruction", str(work / "sfm"), "--images", str(images), "-o", str(tmp_path / "imp")])
    assert code == 0
    report = json.loads((tmp_path / "imp" / "reconstruction.json").read_text())
    assert report["georef"]["source"] == "exif" and report["unscaled"] is False
    assert report["georef"]["rms_m"] == pytest.approx(result.report["georef"]["rms_m"], abs=1e-3)
    # An already georeferenced cloud keeps its origin.
    code = _main(["import-reconstruction", str(work / "sparse"), "--cloud", str(work / "dense" / "fused.ply"),
                  "-o", str(tmp_path / "imp2")])  # fmt: skip
    assert code == 0
    cloud = read_ply(tmp_path / "imp2" / "dense" / "fused.ply")
    assert cloud.geo == result.geo and not cloud.meta["unscaled"]
    assert cloud.meta["scale_sigma"] == result.report["georef"]["scale_sigma"]
    assert len(cloud) == len(read_ply(work / "dense" / "fused.ply"))
    # Nothing to place it by (a plain COLMAP fused.ply in the model frame): unscaled, which measure refuses.
    plain = read_ply(work / "dense" / "fused.ply")
    write_ply(tmp_path / "plain.ply", PointCloud(plain.points, None, {}))
    code = _main(["import-reconstruction", str(work / "sparse"), "--cloud", str(tmp_path / "plain.ply"),
                  "-o", str(tmp_path / "imp3")])  # fmt: skip
    assert code == 0
    assert read_ply(tmp_path / "imp3" / "dense" / "fused.ply").meta["unscaled"] is True


def test_an_import_that_fails_on_the_way_leaves_the_previous_one_whole(survey, tmp_path, monkeypatch, capsys):
    """The model used to be put in place before the cloud was written: a full disk then left a new model
    beside the old cloud, in another frame."""
    import debris_twin.stages.importer

    images, work, _ = survey
    out = tmp_path / "imp"
    cloud = str(work / "dense" / "fused.ply")
    assert _main(["import-reconstruction", str(work / "sparse"), "--cloud", cloud, "-o", str(out)]) == 0

    def written() -> dict:
        return {p.relative_to(out): p.read_bytes() for p in [*(out / "sparse").iterdir(), out / "dense" / "fused.ply"]}

    before = written()
    # The same cloud, placed by the photos' GPS on the unaligned model: another model in the same place.
    second = ["import-reconstruction", str(work / "sfm"), "--images", str(images), "--cloud", cloud,
              "--trust-cloud-frame", "-o", str(out)]  # fmt: skip

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(debris_twin.stages.importer, "write_ply", full_disk)
        assert _main(second) != 0
    assert "error: disk full (outputs written before are kept)" in capsys.readouterr().err
    assert written() == before
    # Without the failure the second import does replace them (the cloud moves by the GPS fit, the model
    # may come out the same): the check above could tell.
    assert _main(second) == 0
    assert (out / "dense" / "fused.ply").read_bytes() != before[Path("dense") / "fused.ply"]


def _centres(model: Path) -> dict[str, np.ndarray]:
    from debris_twin.io.cameras import read_model

    return {v.name: v.center for v in read_model(model)}


def test_import_places_a_cloud_in_the_models_frame_with_the_model(survey, tmp_path):
    """The SfM model and a cloud in its frame (COLMAP's own fused.ply, as PLY or as LAS without a CRS), placed
    by the photos' GPS: the cloud must land where reconstruct put the same points."""
    import laspy

    from debris_twin.geo.georef import umeyama

    images, work, result = survey
    sfm, aligned = _centres(work / "sfm"), _centres(work / "sparse")
    names = sorted(aligned)
    to_sfm = umeyama(np.array([aligned[n] for n in names]), np.array([sfm[n] for n in names]))
    ours = read_ply(work / "dense" / "fused.ply")
    in_sfm = to_sfm.apply(ours.xyz)
    write_ply(tmp_path / "colmap.ply", PointCloud(ours.points.copy(), None, {}))
    moved = read_ply(tmp_path / "colmap.ply")
    moved.points["x"], moved.points["y"], moved.points["z"] = in_sfm.T
    write_ply(tmp_path / "colmap.ply", moved)
    header = laspy.LasHeader(point_format=3, version="1.4")
    header.offsets, header.scales = np.floor(in_sfm.min(axis=0)), np.array([1e-4, 1e-4, 1e-4])
    las = laspy.LasData(header)
    las.x, las.y, las.z = in_sfm.T
    las.write(str(tmp_path / "colmap.las"))
    frame = LocalFrame.from_geo_origin(result.geo)
    for cloud in ("colmap.ply", "colmap.las"):
        out = tmp_path / f"imp_{cloud}"
        code = _main(["import-reconstruction", str(work / "sfm"), "--cloud", str(tmp_path / cloud), "--images",
                      str(images), "-o", str(out)])  # fmt: skip
        assert code == 0, cloud
        placed = read_ply(out / "dense" / "fused.ply")
        expected = LocalFrame.from_geo_origin(placed.geo).enu_from_geodetic(*frame.geodetic_from_enu(ours.xyz))
        err = np.linalg.norm(placed.xyz - expected, axis=1)
        assert len(placed) == len(ours) and np.percentile(err, 99) < 0.01, (cloud, np.percentile(err, 99))


def test_import_of_a_projected_model_and_cloud_and_of_a_cloud_in_another_frame(survey, tmp_path, capsys):
    """An OpenDroneMap/Metashape-style export: model and LAZ in UTM 15N (the LAZ names its CRS). The same LAZ
    beside the SfM model, which is in a frame of its own, is refused: labelled through cameras that do not
    see it, every point would get a wrong class."""
    from debris_twin.geo.georef import umeyama
    from debris_twin.io.lasio import read_las
    from debris_twin.io.tables import load_classes
    from debris_twin.stages.export import write_las

    images, work, result = survey
    ours = read_ply(work / "dense" / "fused.ply")
    labelled = ours.with_fields(**{"class": np.zeros(len(ours), np.uint8)})
    write_las(tmp_path / "site.laz", labelled, load_classes(None))
    utm, _, epsg = read_las(tmp_path / "site.laz")
    assert epsg == 32615
    sample = np.random.default_rng(1).choice(len(ours), 5000, replace=False)
    to_utm = umeyama(ours.xyz[sample], utm[sample])
    assert np.abs(to_utm.apply(ours.xyz[sample]) - utm[sample]).max() < 0.01  # UTM is a similarity of ENU here
    import pycolmap

    rec = pycolmap.Reconstruction(str(work / "sparse"))
    rec.transform(to_utm.to_pycolmap())
    (tmp_path / "utm_model").mkdir()
    rec.write(str(tmp_path / "utm_model"))
    out = tmp_path / "imp"
    assert _main(["import-reconstruction", str(tmp_path / "utm_model"), "--cloud", str(tmp_path / "site.laz"),
                  "-o", str(out)]) == 0  # fmt: skip
    report = json.loads((out / "reconstruction.json").read_text())
    assert report["georef"]["source"] == "EPSG:32615" and report["unscaled"] is False
    placed = read_ply(out / "dense" / "fused.ply")
    offset = np.array(placed.geo.offset)
    assert placed.geo.epsg == 32615 and np.abs(placed.xyz + offset - utm).max() < 1e-6
    centres, truth = _centres(out / "sparse"), _centres(work / "sparse")
    for name, c in truth.items():
        assert np.linalg.norm(centres[name] + offset - to_utm.apply(c[None])[0]) < 1e-3, name
    capsys.readouterr()
    assert _main(["import-reconstruction", str(work / "sfm"), "--cloud", str(tmp_path / "site.laz"),
                  "-o", str(tmp_path / "wrong")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "site.laz: the cloud is not where the model is" in err and len(err.strip().splitlines()) == 1
    assert "--trust-cloud-frame" in err and not (tmp_path / "wrong").exists()
    # The user's word overrides the check (a cloud cropped to a corner, or coloured by intensity).
    assert _main(["import-reconstruction", str(work / "sfm"), "--cloud", str(tmp_path / "site.laz"),
                  "--trust-cloud-frame", "-o", str(tmp_path / "trusted")]) == 0  # fmt: skip


def test_import_of_a_model_and_cloud_in_us_survey_feet_is_metric(survey, tmp_path):
    """The same model and PLY cloud in NAD83 / Wisconsin North (ftUS), EPSG:2287, given with --epsg: the
    work folder is in metres, so distances match the UTM import's to the two projections' scale factors
    (a model read as if its feet were metres would be 3.28 times too large)."""
    import pycolmap

    from debris_twin.geo import crs as C
    from debris_twin.geo.georef import umeyama
    from debris_twin.io.plyio import PointCloud, make_points, write_ply

    images, work, result = survey
    ours = read_ply(work / "dense" / "fused.ply")
    sample = np.random.default_rng(2).choice(len(ours), 4000, replace=False)
    metres = 1200 / 3937
    # Near the origin east-north-up and the State Plane grid differ by a turn and a scale: fitted, as a
    # surveyor's software would have placed the model.
    lat, lon, _ = LocalFrame.from_geo_origin(ours.geo).geodetic_from_enu(ours.xyz[sample])
    east, north = C.from_lonlat("EPSG:2287", lon, lat)
    feet = np.column_stack([east, north, ours.xyz[sample, 2] / metres])
    to_feet = umeyama(ours.xyz[sample], feet, with_scale=True)
    assert abs(to_feet.scale * metres - 1) < 2e-3  # a foot a foot, to the grid's scale factor
    rec = pycolmap.Reconstruction(str(work / "sparse"))
    rec.transform(to_feet.to_pycolmap())
    (tmp_path / "ft_model").mkdir()
    rec.write(str(tmp_path / "ft_model"))
    cloud = PointCloud(make_points(to_feet.apply(ours.xyz), red=ours.points["red"], green=ours.points["green"],
                                   blue=ours.points["blue"]))  # fmt: skip
    write_ply(tmp_path / "cloud_ft.ply", cloud)
    out = tmp_path / "imp"
    assert _main(["import-reconstruction", str(tmp_path / "ft_model"), "--cloud", str(tmp_path / "cloud_ft.ply"),
                  "--epsg", "2287", "-o", str(out)]) == 0  # fmt: skip
    placed = read_ply(out / "dense" / "fused.ply")
    assert placed.geo.epsg == 2287 and placed.geo.units_m()[0] == metres
    centres, truth = _centres(out / "sparse"), _centres(work / "sparse")
    names = sorted(truth)
    got = np.linalg.norm(centres[names[0]] - centres[names[-1]])
    want = np.linalg.norm(truth[names[0]] - truth[names[-1]])
    assert abs(got / want - 1) < 2e-3, (got, want)  # metres, not feet
    # The cloud too (the grid is turned against east-north-up, so lengths, not extents).
    far = np.linalg.norm(placed.xyz[sample] - placed.xyz[sample[0]], axis=1)
    near = np.linalg.norm(ours.xyz[sample] - ours.xyz[sample[0]], axis=1)
    assert np.abs(far - near).max() < 2e-3 * near.max(), np.abs(far - near).max()
    # Back in the file's feet, the cloud is where it was given.
    assert np.abs(placed.geo.to_crs(placed.xyz) - cloud.xyz).max() < 1e-3



# --- Without GPS ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def no_gps(tmp_path_factory):
    images = tmp_path_factory.mktemp("nogps") / "images"
    images.mkdir()
    from PIL import ExifTags

    exif = Image.Exif()  # the camera's EXIF without the GPS
    exif[271], exif[272] = "DJI", "FC300S"
    exif.get_ifd(ExifTags.IFD.Exif).update({37386: 3.61, 41989: 20})
    for name in SUBSET[:6]:
        with Image.open(BRIGHTON / "images" / name) as im:
            im.resize((800, 450), Image.LANCZOS).save(images / name, quality=92, exif=exif)
    work = images.parent / "work"
    result = reconstruct(images, work, with_options(FAST, dense_size=400))
    return images, work, result


def test_without_gps_unscaled_and_measure_refuses(no_gps):
    from debris_twin.io.tables import load_classes
    from debris_twin.stages.measure import validate_labelled

    _, work, result = no_gps
    assert len(result.registered) == 6 and result.unscaled and result.geo is None
    assert any("not metric" in w for w in result.warnings)
    cloud = read_ply(work / "dense" / "fused.ply")
    assert cloud.meta["unscaled"] is True and cloud.geo is None and len(cloud) > 1000
    labelled = cloud.with_fields(**{"class": np.zeros(len(cloud), np.uint8)})
    with pytest.raises(InputError, match="not metric"):
        validate_labelled(labelled, load_classes(None), "fused.ply")


def test_scale_from_two_points(no_gps):
    images, work, result = no_gps
    from debris_twin.io.cameras import read_model

    views = {v.name: v for v in read_model(work / "sparse")}
    a, b = views[SUBSET[0]].center, views[SUBSET[2]].center  # GPS says these are 27.2 m apart
    scaled = reconstruct(images, work, with_options(FAST, dense_size=400, scale_from=(*a, *b, 27.2)))
    skipped = {k: v["skipped"] for k, v in scaled.report["stages"].items()}
    assert skipped["mapping"] and not skipped["georef"]
    assert not scaled.unscaled and scaled.geo is None
    new = {v.name: v for v in read_model(work / "sparse")}
    assert np.linalg.norm(new[SUBSET[0]].center - new[SUBSET[2]].center) == pytest.approx(27.2, rel=1e-6)
    cloud = read_ply(work / "dense" / "fused.ply")
    assert cloud.meta["unscaled"] is False and cloud.meta["scale_sigma"] is None  # as good as the distance given
    # The dense cloud grew with the cameras: its depth below them is now metres (about 40 m).
    cz = np.median([v.center[2] for v in new.values()])
    assert 25 < abs(np.median(cloud.xyz[:, 2]) - cz) < 60


# --- Bad input ------------------------------------------------------------------------------------


def _main(argv):
    """The CLI as users run it (cli.COMMAND_MODULES lists reconstruct and import_reconstruction)."""
    return cli.main(argv)


def _fails(capsys, argv, expected):
    code = _main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert expected in err, err
    assert "Traceback" not in err


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    _fails(capsys, ["reconstruct", str(tmp_path / "images"), "-o", str(tmp_path / "w")], "no images")
    _fails(capsys, ["reconstruct", str(tmp_path / "missing"), "-o", str(tmp_path / "w")], "no such image folder")


def test_too_few_images(tmp_path, capsys):
    d = tmp_path / "images"
    d.mkdir()
    shutil.copyfile(BRIGHTON / "images" / SUBSET[0], d / "a.jpg")
    shutil.copyfile(BRIGHTON / "images" / SUBSET[1], d / "b.jpg")
    (d / "c.jpg").write_bytes(b"\xff\xd8\xff\xe0 broken")
    _fails(capsys, ["reconstruct", str(d), "-o", str(tmp_path / "w")], "2 usable image(s), at least 3 needed")
    err_file = "c.jpg"
    code = _main(["reconstruct", str(d), "-o", str(tmp_path / "w")])
    assert code == 2 and err_file in capsys.readouterr().err


def test_mixed_cameras(tmp_path, capsys):
    d = tmp_path / "images"
    d.mkdir()
    for name in SUBSET[:3]:
        shutil.copyfile(BRIGHTON / "images" / name, d / name)
    with Image.open(BRIGHTON / "images" / SUBSET[3]) as im:
        im.resize((1200, 900)).save(d / "phone.jpg")
    _fails(capsys, ["reconstruct", str(d), "-o", str(tmp_path / "w")], "images from 2 different cameras")


def test_no_overlap(tmp_path, capsys):
    d = tmp_path / "images"
    d.mkdir()
    rng = np.random.default_rng(1)
    for k in range(3):
        # Unrelated textures: plenty of features, no two images of the same scene.
        noise = rng.random((60, 80)).astype(np.float32)
        img = Image.fromarray((noise * 255).astype(np.uint8)).resize((640, 480), Image.BICUBIC)
        img.convert("RGB").save(d / f"{k}.jpg", quality=95)
    _fails(capsys, ["reconstruct", str(d), "-o", str(tmp_path / "w"), "--dense", "off", "--no-progress"],
           "do not overlap")  # fmt: skip


def test_nothing_registered(tmp_path, capsys):
    d = tmp_path / "images"
    d.mkdir()
    # Three copies of one photograph match perfectly but have no baseline: nothing can be triangulated.
    with Image.open(BRIGHTON / "images" / SUBSET[0]) as im:
        small = im.resize((800, 450))
        for k in range(3):
            small.save(d / f"{k}.jpg", quality=95)
    code = _main(["reconstruct", str(d), "-o", str(tmp_path / "w"), "--dense", "off", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "nothing registered: 0 of 3" in err or "do not overlap" in err, err


def test_nothing_registered_says_how_weak_the_best_match_is(tmp_path, capsys):
    """Four photos of one flight line over lawn and lake, at half size: pairs verify, but none has the matches
    the mapper starts from. The message must say so, with the count, not only that nothing registered."""
    import re

    d = tmp_path / "images"
    d.mkdir()
    for name in ("DJI_0018.JPG", "DJI_0019.JPG", "DJI_0020.JPG", "DJI_0021.JPG"):
        with Image.open(BRIGHTON / "images" / name) as im:
            im.resize((800, 450)).save(d / name, quality=95, exif=im.info["exif"])
    code = _main(["reconstruct", str(d), "-o", str(tmp_path / "w"), "--dense", "off", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    found = re.search(r"nothing registered: 0 of 4 .* the best-matched pair of photos shares only (\d+) verified "
                      r"matches, under the 100", err)  # fmt: skip
    assert found and 15 <= int(found.group(1)) < 100, err


def test_dense_cuda_without_cuda(tmp_path, capsys):
    import pycolmap

    if pycolmap.has_cuda:
        pytest.skip("pycolmap has CUDA here")
    (tmp_path / "images").mkdir()
    _fails(capsys, ["reconstruct", str(tmp_path / "images"), "-o", str(tmp_path / "w"), "--dense", "cuda"],
           "needs pycolmap built with CUDA")  # fmt: skip


def test_bad_sidecars(tmp_path, capsys):
    d = tmp_path / "images"
    d.mkdir()
    geo = tmp_path / "geo.txt"
    # Any projected or geographic CRS is read (pyproj); a height datum alone places nothing.
    geo.write_text("EPSG:5703\nDJI_0019.JPG 1 2 3\n")
    _fails(capsys, ["reconstruct", str(d), "-o", str(tmp_path / "w"), "--geo", str(geo)],
           "'EPSG:5703' is a vertical CRS only")  # fmt: skip
    gcp = tmp_path / "gcp.txt"
    gcp.write_text("EPSG:4326\n-91.99 46.84 150 10 20\n")
    _fails(capsys, ["reconstruct", str(d), "-o", str(tmp_path / "w"), "--gcp", str(gcp)], "expected 'geo_x geo_y")
    _fails(capsys, ["reconstruct", str(d), "-o", str(tmp_path / "w"), "--scale-from", "0", "0", "0", "0", "0", "0",
                    "5"], "the two points must differ")  # fmt: skip


@pytest.mark.parametrize("changes", [{"matcher": "spatial"}, {"matcher": "sequential"}, {"mapper": "global"}])
def test_other_matchers_and_mappers(survey, tmp_path, changes):
    images, work, first = survey
    copy = tmp_path / "work"
    shutil.copytree(work, copy, ignore=shutil.ignore_patterns("dense"))
    result = reconstruct(images, copy, with_options(FAST, dense="off", **changes))
    stages = result.report["stages"]
    assert stages["features"]["skipped"] and not stages["mapping"]["skipped"]
    if "matcher" in changes:
        assert not stages["matches"]["skipped"]
        assert json.loads((copy / ".stages" / "matches.json").read_text())["result"]["matcher"] == changes["matcher"]
    assert result.registered == SUBSET
    assert result.report["georef"]["rms_m"] < 1.5
    assert result.report["georef"]["inliers"] == 8


def test_interrupted_stereo_resumes_per_view(survey):
    """A run stopped inside the stereo stage keeps the depth maps it finished and computes only the rest."""
    images, work, _ = survey
    maps = sorted((work / "dense" / "stereo" / "depth_maps").glob("*.photometric.bin"))
    assert len(maps) == len(SUBSET)
    mtimes = {p.name: p.stat().st_mtime_ns for p in maps}
    (work / ".stages" / "stereo.json").unlink()  # as if killed before the stage finished
    maps[0].unlink()
    result = reconstruct(images, work, FAST)
    assert not result.report["stages"]["stereo"]["skipped"]
    after = {p.name: p.stat().st_mtime_ns for p in (work / "dense" / "stereo" / "depth_maps").glob("*.photometric.bin")}
    assert set(after) == set(mtimes)
    redone = [n for n in after if after[n] != mtimes.get(n)]
    assert redone == [maps[0].name]


def test_stereo_workers_that_cannot_start_are_an_error_not_a_hang(survey, tmp_path):
    """A script that runs the stereo at import time: its spawned workers cannot start. That used to
    start workers for ever; it must stop with the reason."""
    import subprocess
    import sys

    _, work, _ = survey
    dense = tmp_path / "dense"
    shutil.copytree(work / "dense", dense, symlinks=True)
    for path in sorted((dense / "stereo" / "depth_maps").glob("*.photometric.bin"))[:2]:
        path.unlink()
    script = tmp_path / "unguarded.py"
    script.write_text("from debris_twin.stages.mvs import MvsOptions, run_mvs\n"
                      f"run_mvs({str(dense)!r}, MvsOptions(), workers=2)\n")  # fmt: skip
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    assert "a stereo worker process stopped" in done.stderr and "__main__" in done.stderr


_ONE_WORKER = """
import json, os, sys
from pathlib import Path
import cv2
from debris_twin.stages.mvs import MvsOptions, _Workspace, load_views, stereo_worker_bytes
src, scratch = Path(sys.argv[1]), Path(sys.argv[2])
for name in ("images", "sparse"):
    os.symlink(src / name, scratch / name)
for name in ("depth_maps", "normal_maps"):
    (scratch / "stereo" / name).mkdir(parents=True)
cv2.setNumThreads(1)
options = MvsOptions()
views = load_views(scratch, options)
work = _Workspace(scratch, views, options)
for i in range(len(views)):
    work.photometric(i)
pixels = max(v.width * v.height for v in views)
# VmHWM, not ru_maxrss: the latter carries the forking parent's peak across exec.
peak = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM")) * 1024
print(json.dumps({"peak": peak, "estimate": stereo_worker_bytes(pixels, options)}))
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the peak from /proc")
def test_one_stereo_worker_stays_within_its_planned_memory(survey, tmp_path):
    import subprocess
    import sys

    _, work, _ = survey
    out = subprocess.run([sys.executable, "-c", _ONE_WORKER, str(work / "dense"), str(tmp_path)],
                         capture_output=True, text=True, check=True)  # fmt: skip
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    # The planner's estimate (stereo_worker_bytes) against what one worker took over every view.
    assert 0.7 < figures["peak"] / figures["estimate"] < 1.15, figures


def test_stereo_workers_are_planned_from_the_memory_budget():
    from debris_twin.stages.mvs import MvsOptions, plan_workers, stereo_worker_bytes

    options = MvsOptions()
    each = stereo_worker_bytes(2_488_852, options)  # the 12 MP survey's dense size
    assert 0.6e9 < each < 0.75e9
    assert plan_workers(8, 2_488_852, options, None) == (8, "")
    assert plan_workers(8, 2_488_852, options, 8.5 * each) == (8, "")
    workers, why = plan_workers(8, 2_488_852, options, 3.5 * each)
    assert workers == 3 and why.startswith("stereo on 3 worker(s), not 8: each needs about 0.")
    assert plan_workers(4, 2_488_852, options, 0.1 * each)[0] == 1  # never none: one view at a time
    assert stereo_worker_bytes(2_488_852, MvsOptions(edge_sources=2)) > each
