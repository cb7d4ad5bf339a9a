"""The HTML report is self-contained and ranks what to secure first."""

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from debris_twin.cli.main import main
from debris_twin.io.debris_table import read_table
from debris_twin.io.plyio import read_ply

ROOT = Path(__file__).resolve().parents[1]


def test_report_is_self_contained_and_ranked(tmp_path, capsys):
    shutil.copy(ROOT / "scenes" / "demo_labelled.ply", tmp_path / "c.ply")
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 0
    assert main(["risk", str(out)]) == 0
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    # Nothing outside the file: every image is embedded.
    assert not re.search(r"""(src|href)=['"](?!data:)""", page)
    assert page.count("data:image/png;base64,") >= 6  # five heatmaps and the energy plot
    rows = read_table(out / "debris.csv")
    # The action list: earliest category to fly first, then the larger energy at category 3.
    table = page.split("What to secure or remove")[1].split("</table>")[0]
    ids = [int(m) for m in re.findall(r"<tr class='[a-z]*'><td>\d+</td><td>(\d+)</td>", table)]
    expected = sorted(rows, key=lambda r: (int(r["flies_from_cat"]) or 99, -float(r["ke_cat3_J"])))
    assert ids == [r["id"] for r in expected]
    # Printed, a long list runs over pages: its header is a thead, which repeats on each of them.
    assert re.search(r"<table class='ranked'><thead><tr><th>rank</th>.*?</tr></thead><tbody>\s*<tr class=", table)
    assert "Method and limits" in page and "Provenance" in page
    # The outline's share of every stated error is named, at the size this cloud's spacing gives.
    sigma = read_ply(out / "risk.ply").meta["outline_sigma_m"]
    assert 0.01 < sigma < 0.2
    assert f"&plusmn; {100 * sigma:.1f} cm all round" in page


def test_report_says_what_labelled_the_photos_and_how_well(tmp_path):
    import json

    shutil.copy(ROOT / "scenes" / "demo_labelled.ply", tmp_path / "c.ply")
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 0
    assert main(["risk", str(out)]) == 0
    (out / "run.json").write_text(json.dumps({"labels": "network segmenter.onnx"}))
    (out / "masks").mkdir()
    accuracy = {"miou_debris": 0.5504, "iou": {"background": 0.99, "metal_girder": 0.30, "portable_toilet": 0.64,
                                               "pvc_pipe": 0.80, "plywood": 0.75, "metal_pipe": 0.27}}  # fmt: skip
    (out / "masks" / "segment.json").write_text(json.dumps({"model_version": "segnet X", "model_accuracy": accuracy}))
    assert main(["report", str(out)]) == 0
    limits = (out / "report.html").read_text().split("Method and limits")[1]
    assert "network segnet X" in limits and "mean IoU of 0.55" in limits
    assert "weakest on Metal pipe 0.27 and Metal girder 0.30" in limits
    (out / "run.json").write_text(json.dumps({"labels": "truth"}))
    assert main(["report", str(out)]) == 0
    assert "true masks, not the network" in (out / "report.html").read_text()


def test_report_says_how_good_the_survey_is(tmp_path):
    import json

    shutil.copy(ROOT / "scenes" / "demo_labelled.ply", tmp_path / "c.ply")
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 0
    assert main(["risk", str(out)]) == 0
    georef = {"source": "exif", "inliers": 30, "rms_m": 0.9066, "scale_sigma": 0.0093,
              "gsd": {"per_pixel": 0.0304, "image_size": 800}}  # fmt: skip
    recon = {"registered": [f"{k:04d}.jpg" for k in range(29)], "rejected": {"0029.jpg": "only 12 features"},
             "georef": georef}  # fmt: skip
    (out / "reconstruction.json").write_text(json.dumps(recon))
    (out / "masks").mkdir()
    segment = {"network_long_side": 1024, "calibrated_network_pixel_m": 0.0377}
    (out / "masks" / "segment.json").write_text(json.dumps(segment))
    assert main(["report", str(out)]) == 0
    survey = (out / "report.html").read_text().split("How good the survey is")[1].split("</ul>")[0]
    assert "29 of 30 used. Left out: 0029.jpg (only 12 features)" in survey
    assert "3.0 cm per photo pixel" in survey and "within 0.91 m RMS" in survey
    assert "&plusmn; 0.9 %" in survey and "further &plusmn; 2.8 %" in survey  # volumes go with the scale cubed
    # measure read no scale sigma from this cloud: the report must not claim the objects' errors hold it.
    # 3.04 cm x 800 / 1024 = 2.4 cm per network pixel, finer than the 3.8 cm of the calibration.
    assert "2.4 cm of ground per network pixel" in survey and "fitted at 3.8 cm</b>" in survey
    assert "come out wider" in survey
    segment["network_long_side"] = 640  # 3.8 cm: as calibrated
    (out / "masks" / "segment.json").write_text(json.dumps(segment))
    assert main(["report", str(out)]) == 0
    assert "close to the 3.8 cm its volume calibration" in (out / "report.html").read_text()
    # Measured with the survey's scale sigma, each object's error holds it, and the report says so.
    before = {r["id"]: r for r in read_table(out / "debris.csv")}
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out), "--scale-sigma", "0.0093"]) == 0
    assert main(["risk", str(out)]) == 0 and main(["report", str(out)]) == 0
    for row in read_table(out / "debris.csv"):
        old = before[row["id"]]
        assert row["volume_err_m3"] == pytest.approx(np.hypot(old["volume_err_m3"], 0.0279 * row["volume_m3"]),
                                                     abs=2e-5)  # fmt: skip
    page = (out / "report.html").read_text()
    assert "carries &plusmn; 2.8 % that moves them all together (part of each object&rsquo;s &plusmn;)" in page
    assert "did not see and the scale." in page


def test_report_says_an_imported_reconstruction_is_another_tools(tmp_path):
    import json

    shutil.copy(ROOT / "scenes" / "demo_labelled.ply", tmp_path / "c.ply")
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 0
    assert main(["risk", str(out)]) == 0
    recon = {"imported": {"model": "/home/surveyor/jobs/odm_site/opensfm_colmap", "cloud": None},
             "registered": ["a.jpg", "b.jpg"], "georef": {"source": "EPSG:32615"}}  # fmt: skip
    (out / "reconstruction.json").write_text(json.dumps(recon))
    assert main(["report", str(out)]) == 0
    survey = (out / "report.html").read_text().split("How good the survey is")[1].split("</ul>")[0]
    assert "imported (the model odm_site/opensfm_colmap)" in survey and "/home/surveyor" not in survey
    assert "Placed in EPSG:32615" in survey
    recon["imported"]["cloud"] = "/home/surveyor/jobs/odm_site/odm_georeferenced_model.laz"
    (out / "reconstruction.json").write_text(json.dumps(recon))
    assert main(["report", str(out)]) == 0
    assert "and the dense cloud odm_site/odm_georeferenced_model.laz" in (out / "report.html").read_text()


def test_a_site_without_debris_gives_an_empty_list_and_says_so(tmp_path):
    """A clean survey is a common, good outcome: every stage after projection must take it (measure used to
    stop with a traceback when no cell held debris), and the report must say what it does not vouch for."""
    import json

    cloud = read_ply(ROOT / "scenes" / "demo_labelled.ply")
    cloud.points["class"][:] = 0
    from debris_twin.io.plyio import write_ply

    write_ply(tmp_path / "clean.ply", cloud)
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "clean.ply"), "-o", str(out)]) == 0
    assert read_table(out / "debris.csv") == []
    assert main(["risk", str(out)]) == 0 and main(["export", str(out)]) == 0
    assert json.loads((out / "objects.geojson").read_text())["features"] == []
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert "No loose debris of the classes this tool knows" in page and "That is not a clearance" in page
    assert "0 loose objects found" in page


def _measured_and_rated(tmp_path: Path, geo=None) -> Path:
    from debris_twin.io.plyio import PointCloud, write_ply

    cloud = read_ply(ROOT / "scenes" / "demo_labelled.ply")
    if geo is not None:
        cloud = PointCloud(cloud.points, geo, cloud.meta)
    write_ply(tmp_path / "c.ply", cloud)
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 0
    assert main(["risk", str(out), "--no-heatmaps"]) == 0
    return out


def test_report_says_when_the_survey_was_flown(tmp_path):
    """The photos' EXIF DateTimeOriginal: what reconstruct recorded, else the registered photos where they are."""
    import json
    from datetime import datetime

    from PIL import Image

    from debris_twin.io.exif import PhotoMeta, write_jpeg_with_exif

    out = _measured_and_rated(tmp_path)
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.new("RGB", (64, 64)).save(tmp_path / "plain.jpg")
    for name, when in (("a.jpg", datetime(2024, 9, 12, 10, 1, 33)), ("b.jpg", datetime(2024, 9, 12, 10, 24, 5)),
                       ("c.jpg", datetime(2024, 9, 14, 9, 0, 0))):  # fmt: skip
        write_jpeg_with_exif(tmp_path / "plain.jpg", photos / name,
                             PhotoMeta(25.76, -80.19, 40.0, 4.5, 6.3, 64, 64, time=when))  # fmt: skip

    def head(recon: dict) -> str:
        (out / "reconstruction.json").write_text(json.dumps(recon))
        assert main(["report", str(out)]) == 0
        return (out / "report.html").read_text().split("Survey date: ")[1].split(". Coordinate")[0]

    assert head({"images_dir": str(photos), "registered": ["a.jpg", "b.jpg"]}) == \
        "2024-09-12 (photos taken 10:01 to 10:24, camera clock)"  # fmt: skip
    assert head({"images_dir": str(photos), "registered": ["a.jpg", "b.jpg", "c.jpg"]}) == "2024-09-12 to 2024-09-14"
    assert head({"images_dir": str(tmp_path / "moved"), "registered": ["a.jpg"]}) == "unknown"
    recorded = {"capture_times": {"first": "2024:09:12 10:01:33", "last": "2024:09:13 16:00:00"}}
    assert head({**recorded, "images_dir": str(tmp_path / "moved")}) == "2024-09-12 to 2024-09-13"
    (out / "reconstruction.json").unlink()
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert "Survey date: unknown." in page and "<td class='l'>survey date</td><td class='l'>unknown</td>" in page


def test_report_names_a_projected_crs_and_gives_its_objects_lat_lon(tmp_path):
    import pyproj

    from debris_twin.io.debris_table import read_table
    from debris_twin.io.plyio import GeoOrigin
    from debris_twin.stages import report

    offset = (581047.0, 2849543.0, 2.0)
    out = _measured_and_rated(tmp_path, GeoOrigin.of_crs("EPSG:6346+5703", offset))
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    head = page.split("Coordinate system: ")[1].split("</p>")[0]
    assert head.startswith("NAD83(2011) / UTM zone 17N + NAVD88 height (EPSG:6346+5703); latitudes and longitudes "
                           "through ") and "good to about 2 m" in head  # fmt: skip
    # Every object's latitude and longitude, as PROJ gives them from its NAD83(2011) / UTM position.
    to_wgs84 = pyproj.Transformer.from_crs(6346, 4326, always_xy=True)
    rows = read_table(out / "debris.csv")
    for r in rows[:3]:
        lon, lat = to_wgs84.transform(offset[0] + r["x"], offset[1] + r["y"])
        assert re.search(rf"<td>{r['id']}</td>.*?<td class='l'>{lat:.6f}, {lon:.6f}</td>", page), r["id"]
        # from the table's own columns where it has them, else from the cloud's origin: the same
        bare = {k: v for k, v in r.items() if k not in ("latitude", "longitude")}
        assert report._lat_lons(GeoOrigin.of_crs("EPSG:6346+5703", offset), [bare]) == [f"{lat:.6f}, {lon:.6f}"]
    assert "6346" in page.split("geographic origin (as in the files)")[1]
    # The demo's own WGS84 origin is named as such, and a cloud without one says so.
    wgs84 = report._crs_text(GeoOrigin(lat=25.7617, lon=-80.1918, alt=2.0))
    assert wgs84.startswith("WGS 84 (EPSG:4326)") and "25.761700, -80.191800" in wgs84
    assert report._crs_text(None).startswith("none")
    assert report._crs_text(GeoOrigin.of_crs("EPSG:2236", (920000.0, 512000.0, 10.0))).startswith(
        "NAD83 / Florida East (ftUS) (EPSG:2236), in US survey feet")  # fmt: skip
