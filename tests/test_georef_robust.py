"""Georeferencing that survives a consumer camera's GPS (issue #25): the vertical from the photos, heading,
scale and position from the horizontal GPS, the GPS altitude as an offset plus a drift; focal length from
the focal plane resolution; the generator's GPS noise model.

The fit is checked without rendering: the flight of scenes/gps_drift.toml (75 nadir photos over a
300 x 220 m site, 5 m of horizontal GPS noise, 100 m of altitude drift) is planned by the generator, its
GPS made by the generator's own noise model, and its true cameras put into a model frame by a known
similarity (a tilt, a scale and a shift), as SfM would give them. The demo site checks it end to end.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from debris_twin.geo.georef import Similarity, ransac_similarity
from debris_twin.geo.georef_fit import capture_order, fit_gps, fit_info, level_from_photos, trust
from debris_twin.io.images import ImageInfo, focal_px_from_exif, read_image_info
from debris_twin.stages.reconstruct import focal_prior_source
from debris_twin.synth.site_spec import load_spec, parse_spec
from sites import site_module

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
STREAM_GPS = 6  # addon/site/sitedir.py's random stream for the GPS


def _addon():
    return site_module("layout"), site_module("flight")


def _flight(spec):
    """True camera centres, viewing directions (world) and the photos' GPS errors, as make_site makes them."""
    layout, flight = _addon()
    shots = layout.build_site(spec).shots
    centres = np.array([s.center for s in shots])
    dirs = np.array([s.R.T @ [0.0, 0.0, 1.0] for s in shots])
    return centres, dirs, flight.gps_errors(spec, len(shots), np.random.default_rng([spec.seed, STREAM_GPS]))


def _model_frame(seed: int) -> Similarity:
    """World to a model frame: any rotation (tilts included), scale and shift, as SfM leaves it."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    return Similarity(float(rng.uniform(0.05, 3.0)), R, rng.normal(0, 20, 3))


def _fit(centres, dirs, gps, seed=0, **kw):
    to_model = _model_frame(seed)
    fit = fit_gps(to_model.apply(centres), dirs @ to_model.R.T, gps, np.arange(len(centres)), 5.0, **kw)
    return fit, to_model.then(fit.similarity)  # world to world: the identity when the fit is exact


def _tilt_deg(sim: Similarity) -> float:
    return math.degrees(math.acos(min(1.0, sim.R[2, 2])))


def test_drifting_consumer_gps_keeps_the_site_level_and_the_scale():
    spec = load_spec(SCENES / "gps_drift.toml")
    centres, dirs, err = _flight(spec)
    assert len(centres) == 75 and err[-1, 2] - err[0, 2] == pytest.approx(100, abs=10)
    gps = centres + err
    fit, residual = _fit(centres, dirs, gps)
    assert fit.level.source == "nadir photos" and fit.level.nadir_photos == 75
    assert _tilt_deg(residual) < 2.0
    assert abs(residual.scale - 1) < 0.02
    # The stated sigma covers the scale's true error (within two of it, as 95 % of flights would be; see
    # test_scale_sigma_is_a_one_sigma); 5 m of noise over 75 photos on this site fixes the scale to 0.65 %.
    assert abs(residual.scale - 1) < 2 * fit.scale_sigma and fit.scale_sigma < 0.01
    horizontal = np.linalg.norm(residual.apply(centres)[:, :2] - centres[:, :2], axis=1)
    assert horizontal.max() < spec.flight.gps_noise_m, horizontal
    assert fit.drift_m == pytest.approx(100, abs=3) and fit.used.all()
    info, warnings = fit_info(fit, [f"{i:04d}.jpg" for i in range(75)], "file names", 5.0)
    assert info["altitude_drift_m"] == pytest.approx(100, abs=3) and info["cameras_used"] == 75
    assert 5 < info["horizontal_rms_m"] < 9 and 2 < info["vertical_rms_m"] < 4  # the spec's 5 and 3 m
    # 5 m per axis with a 5 m threshold: under half the photos are "within" it, which is said.
    assert not info["trusted"] and "only" in info["untrusted_reason"]
    assert any("drifts by +" in w for w in warnings) and any("--gcp" in w for w in warnings)
    # What the 3D fit did with the same GPS: a consensus of a few, the site tilted and the scale off.
    to_model = _model_frame(0)
    sim, inliers = ransac_similarity(to_model.apply(centres), gps, 5.0)
    assert inliers.sum() < 20 and _tilt_deg(to_model.then(sim)) > 10


def test_clean_gps_is_as_good_as_the_3d_fit():
    # The same flight with a good drone's GPS: 0.5 m east and north, 0.75 m up, no drift (the demo's).
    centres, dirs, _ = _flight(load_spec(SCENES / "gps_drift.toml"))
    ours, theirs = [], []
    for seed in range(20):
        noise = np.random.default_rng(seed).normal(size=centres.shape) * [0.5, 0.5, 0.75]
        fit, residual = _fit(centres, dirs, centres + noise, seed)
        to_model = _model_frame(seed)
        sim, _ = ransac_similarity(to_model.apply(centres), centres + noise, 5.0)
        ours.append((abs(residual.scale - 1), _tilt_deg(residual), fit.consistent.mean()))
        theirs.append((abs(to_model.then(sim).scale - 1), _tilt_deg(to_model.then(sim))))
    ours, theirs = np.array(ours), np.array(theirs)
    # The scale from the horizontal alone is within 10 % of the 3D fit's error; the level is better than the
    # GPS altitudes give (2 degrees of jitter per photo, averaged over 75), and every photo is consistent.
    assert np.sqrt(np.mean(ours[:, 0] ** 2)) < 1.1 * np.sqrt(np.mean(theirs[:, 0] ** 2))
    assert ours[:, 1].max() < 1.0 and ours[:, 2].min() == 1.0


def test_scale_sigma_is_a_one_sigma():
    spec = load_spec(SCENES / "gps_drift.toml")
    centres, dirs, _ = _flight(spec)
    z = []
    for seed in range(60):
        rng = np.random.default_rng(100 + seed)
        gps = centres + rng.normal(size=centres.shape) * [5.0, 5.0, 3.0]
        gps[:, 2] += np.linspace(0, 100, len(gps))
        fit, residual = _fit(centres, dirs, gps, seed)
        z.append(abs(residual.scale - 1) / fit.scale_sigma)
    assert 0.55 < np.mean(np.array(z) < 1) < 0.82, z  # 68 % for a true one sigma


def test_a_camera_pitched_forward_on_lines_flown_both_ways_still_gives_the_vertical():
    layout, _ = _addon()
    spec = load_spec(SCENES / "gps_drift.toml")
    shots = layout.build_site(spec).shots
    centres = np.array([s.center for s in shots])
    p = math.radians(8.0)  # about the image's x axis: the view leans the way the drone flies, as it flies
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)], [0.0, math.sin(p), math.cos(p)]])
    dirs = np.array([(pitch @ s.R).T @ [0.0, 0.0, 1.0] for s in shots])
    lean = np.degrees(np.arccos(-dirs[:, 2]))
    assert np.median(lean) > 6  # every photo 8 degrees (and the jitter) off the vertical
    fit, residual = _fit(centres, dirs, centres)
    assert fit.level.nadir_photos == 75 and _tilt_deg(residual) < 1.0


def test_bad_fixes_are_left_out_and_heights_may_be_missing():
    spec = load_spec(SCENES / "gps_drift.toml")
    centres, dirs, err = _flight(spec)
    gps = centres + err
    gps[[3, 30, 60], :2] += [[150.0, 0.0], [0.0, -90.0], [60.0, 60.0]]  # fixes from before the lock
    gps[10:20, 2] = np.nan  # no height (a geo.txt line with x and y only)
    fit, residual = _fit(centres, dirs, gps)
    assert set(np.flatnonzero(~fit.used)) == {3, 30, 60}
    assert _tilt_deg(residual) < 2.0 and abs(residual.scale - 1) < 0.02
    assert np.isnan(fit.vertical[10:20]).all() and fit.drift_m == pytest.approx(100, abs=5)


def test_vertical_from_the_ground_when_no_photo_looks_down():
    rng = np.random.default_rng(1)
    # One oblique pass, all looking north 30 degrees off the vertical, over a level field with a few boxes.
    centres = np.column_stack([rng.uniform(-50, 50, 40), rng.uniform(-60, -40, 40), np.full(40, 40.0)])
    t = math.radians(30)
    dirs = np.tile([0.0, math.sin(t), -math.cos(t)], (40, 1)) + rng.normal(0, 0.01, (40, 3))
    ground = np.column_stack([rng.uniform(-60, 60, 3000), rng.uniform(-30, 60, 3000), rng.normal(0, 0.05, 3000)])
    ground[:300, 2] += rng.uniform(0.5, 3.0, 300)
    level = level_from_photos(dirs, centres, ground)
    assert level.source == "nadir photos"  # one pass is one group: it looks the same way
    # Fewer than a fifth in any group (every photo its own way): the ground's plane.
    dirs = rng.normal(size=(40, 3))
    dirs[:, 2] = -np.abs(dirs[:, 2]) - 0.5
    level = level_from_photos(dirs, centres, ground)
    assert level.source == "ground plane" and (level.R @ [0, 0, 1])[2] > 0.999
    assert level_from_photos(dirs, centres, None).source == ""  # nothing to level by: the caller fits in 3D
    assert fit_gps(centres, dirs, centres, np.arange(40), 5.0) is None


def test_capture_order_and_trust():
    names = ["b.jpg", "a.jpg", "c.jpg"]
    tau, source = capture_order(names, ["2024:08:01 12:00:10", "2024:08:01 12:00:00.50", "2024:08:01 12:01:00"])
    assert source == "EXIF DateTimeOriginal" and tau.tolist() == pytest.approx([9.5, 0.0, 59.5])
    tau, source = capture_order(names, ["2024:08:01 12:00:00"] * 3)  # one stamp on all: no clock
    assert source == "file names" and tau.tolist() == [1, 0, 2]
    assert capture_order(names, [None, "2024:08:01 12:00:00", None])[1] == "file names"
    assert trust(75, 38, 0.01) is None and "37 of 75" in trust(75, 37, 0.01)
    assert "3.1 %" in trust(75, 75, 0.031) and trust(75, 75, None) is None


def test_focal_length_from_the_focal_plane_resolution(tmp_path):
    # A Canon PowerShot: 4.5 mm, 16,393 px per inch on the sensor, 4,000 px wide: about 2,900 px.
    assert focal_px_from_exif(4.5, 16393.0, 2, 4000, 4000) == pytest.approx(2904.3, abs=0.1)
    assert focal_px_from_exif(4.5, 6453.9, 3, 4000, 4000) == pytest.approx(2904.3, abs=0.1)  # per cm
    assert focal_px_from_exif(4.5, 645.39, 4, 4000, 4000) == pytest.approx(2904.3, abs=0.1)  # per mm
    assert focal_px_from_exif(4.5, 16393.0, 2, 4000, 1000) == pytest.approx(726.1, abs=0.1)  # resized photo
    assert focal_px_from_exif(4.5, 16393.0, 2, None, 4000) == pytest.approx(2904.3, abs=0.1)
    assert focal_px_from_exif(None, 16393.0, 2, 4000, 4000) is None
    assert focal_px_from_exif(4.5, None, 2, 4000, 4000) is None
    assert focal_px_from_exif(4.5, 16393.0, 7, 4000, 4000) is None  # not a unit EXIF defines

    def photo(name, plane=True):
        exif = Image.Exif()
        sub = exif.get_ifd(0x8769)
        sub.update({37386: 4.5, 40962: 400, 36867: "2024:08:01 12:00:00"})  # FocalLength, width, time
        if plane:
            sub.update({41486: 1639.3, 41488: 2})  # a tenth of the camera's: this photo is 400 px wide
        Image.fromarray(np.zeros((300, 400, 3), np.uint8)).save(tmp_path / name, exif=exif)
        return read_image_info(tmp_path / name, name)

    a, b = photo("a.jpg"), photo("b.jpg")
    assert a.focal_35mm is None and a.focal_px == pytest.approx(290.43, abs=0.01) and a.time == "2024:08:01 12:00:00"
    assert focal_prior_source([a, b]) == (pytest.approx(290.43, abs=0.01),
                                          "EXIF focal length and focal plane resolution")  # fmt: skip
    c = photo("c.jpg", plane=False)
    assert c.focal_px is None
    focal, source = focal_prior_source([a, c])
    assert focal is None and source.startswith("COLMAP default")
    # The 35 mm equivalent, where there is one, comes first (as before).
    d = ImageInfo("d.jpg", 1600, 1200, "x", "y", 8.8, 24.0, None, None, None, "s", focal_px=1.0)
    assert focal_prior_source([d]) == (pytest.approx(24 / 36 * 1600), "EXIF 35 mm equivalent")


def test_gps_noise_model_in_the_spec():
    layout, flight = _addon()
    spec = load_spec(SCENES / "demo.toml")
    record = json.loads((SCENES / "demo" / "truth" / "site.json").read_text())
    shots = layout.build_site(spec).shots
    # Without the newer keys: the same draws as the shipped demo's (and the same spec digest).
    err = flight.gps_errors(spec, len(shots), np.random.default_rng([spec.seed, STREAM_GPS]))
    np.testing.assert_array_equal(err, [s["gps_error_m"] for s in record["shots"]])
    assert record["spec_digest"] == spec.digest()
    data = {"name": "t", "site": {"size_m": [20.0, 16.0], "origin": {"lat": 25.76, "lon": -80.19, "alt": 2.0}},
            "flight": {"images": 12, "gps_noise_m": 2.0, "gps_vertical_noise_m": 0.0, "gps_altitude_drift_m": -40.0}}
    drifting = parse_spec(data)
    assert drifting.digest() != parse_spec({**data, "flight": {"images": 12, "gps_noise_m": 2.0}}).digest()
    err = flight.gps_errors(drifting, 12, np.random.default_rng(0))
    np.testing.assert_allclose(err[:, 2], np.linspace(0, -40, 12))  # no vertical noise: the drift alone
    assert 0.5 < err[:, :2].std() < 4


DEMO = SCENES / "demo"


def _demo_geo_txt(path: Path, horizontal: float, vertical: float, drift: float, seed: int) -> None:
    from debris_twin.io import exif

    record = json.loads((DEMO / "truth" / "site.json").read_text())
    o = record["geo_origin"]
    centres = np.array([s["center_m"] for s in record["shots"]])
    err = np.random.default_rng(seed).normal(size=centres.shape) * [horizontal, horizontal, vertical]
    err[:, 2] += np.linspace(0.0, drift, len(centres))
    exif.write_geo_txt(path, [s["name"] for s in record["shots"]],
                       exif.enu_to_wgs84(centres + err, o["lat"], o["lon"], o["alt"]))  # fmt: skip


def _against_truth(work: Path, geo) -> tuple[float, float, np.ndarray]:
    """(tilt in degrees, scale, horizontal camera centre errors in m) of a reconstruction against the truth."""
    from debris_twin.geo.georef import LocalFrame, umeyama
    from debris_twin.io.cameras import read_model

    record = json.loads((DEMO / "truth" / "site.json").read_text())
    truth = {s["name"]: np.array(s["center_m"]) for s in record["shots"]}
    ours = {v.name: v.center for v in read_model(work / "sparse")}
    names = sorted(ours)
    P = LocalFrame(**record["geo_origin"]).enu_from_geodetic(
        *LocalFrame.from_geo_origin(geo).geodetic_from_enu(np.array([ours[n] for n in names])))
    T = np.array([truth[n] for n in names])
    sim = umeyama(P, T)
    return _tilt_deg(sim), 1.0 / sim.scale, np.linalg.norm(P[:, :2] - T[:, :2], axis=1)


@pytest.mark.skipif(not (DEMO / "images").is_dir(), reason="scenes/demo is not rendered here")
def test_demo_with_a_drifting_gps_end_to_end(tmp_path, capsys):
    """The demo's photos with a geo.txt whose altitude drifts by 100 m over the flight: the 3D fit tilted
    this one by 53 degrees and made it 36 % large; measured here, 0.3 degrees and 0.8 % (0.9 % sigma)."""
    import shutil

    from debris_twin.cli.main import main
    from debris_twin.io.plyio import GeoOrigin
    from debris_twin.stages.reconstruct import ReconstructOptions, reconstruct, with_options

    _demo_geo_txt(tmp_path / "drift.txt", 0.5, 0.75, 100.0, 1)
    work = tmp_path / "work"
    result = reconstruct(DEMO / "images", work, with_options(ReconstructOptions(), geo=str(tmp_path / "drift.txt"),
                                                             dense="off"))  # fmt: skip
    g = result.report["georef"]
    assert g["level_from"] == "nadir photos" and g["cameras_used"] == g["images_with_gps"] == 30
    assert g["altitude_drift_m"] == pytest.approx(100, abs=5) and g["time_order"] == "file names"
    assert g["horizontal_rms_m"] < 1.2 and g["vertical_rms_m"] < 1.2 and g["trusted"]
    tilt, scale, horizontal = _against_truth(work, result.geo)
    assert tilt < 2.0 and abs(scale - 1) < 0.02 and abs(scale - 1) < 2 * g["scale_sigma"]
    assert horizontal.max() < 1.0
    assert any("drifts by +" in w for w in result.warnings)
    # 5 m of horizontal noise on this 30 m site: a scale sigma of several percent, said, and refused when asked.
    _demo_geo_txt(tmp_path / "noisy.txt", 5.0, 3.0, 100.0, 2)
    shutil.copytree(work, tmp_path / "noisy", symlinks=True)
    args = ["reconstruct", str(DEMO / "images"), "-o", str(tmp_path / "noisy"), "--geo", str(tmp_path / "noisy.txt"),
            "--dense", "off", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert sum("georeference not trusted" in line and "--gcp" in line for line in err.splitlines()) == 1
    g = json.loads((tmp_path / "noisy" / "reconstruction.json").read_text())["georef"]
    assert not g["trusted"] and g["scale_sigma"] > 0.03
    tilt, scale, _ = _against_truth(tmp_path / "noisy", GeoOrigin.from_json(json.dumps(g["geo"]), "geo"))
    assert tilt < 2.0 and abs(scale - 1) < 2 * g["scale_sigma"]
    assert main(args + ["--strict-georef"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refused: --strict-georef" in err[0] and "Traceback" not in err[0]


def test_report_gives_the_fit_and_says_when_it_cannot_be_trusted(tmp_path):
    import shutil

    from debris_twin.cli.main import main

    shutil.copy(SCENES / "demo_labelled.ply", tmp_path / "c.ply")
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 0 and main(["risk", str(out)]) == 0
    georef = {"source": "exif", "fit": "level from photos, horizontal GPS", "level_from": "nadir photos",
              "images_with_gps": 75, "cameras_used": 75, "inliers": 25, "rms_m": 7.1, "horizontal_rms_m": 6.52,
              "vertical_rms_m": 2.76, "altitude_drift_m": 98.3, "scale_sigma": 0.0065, "trusted": False,
              "untrusted_reason": "only 25 of 75 cameras agree with the GPS fit"}  # fmt: skip
    (out / "reconstruction.json").write_text(json.dumps({"georef": georef, "options": {"gps_threshold": 5.0}}))
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    survey = page.split("How good the survey is")[1].split("</ul>")[0]
    assert "horizontal GPS of 75 of 75 photos (25 within 5 m)" in survey and "6.52 m RMS horizontally" in survey
    assert "2.76 m vertically after the GPS altitude&#x27;s drift of +98.3 m" in survey or \
        "2.76 m vertically after the GPS altitude's drift of +98.3 m" in survey  # fmt: skip
    warnings = page.split("Warnings from the measurement")[1].split("</ul>")[0]
    assert "georeference not trusted: only 25 of 75 cameras agree with the GPS fit" in warnings and "--gcp" in warnings
    georef.update(trusted=True, untrusted_reason=None)
    (out / "reconstruction.json").write_text(json.dumps({"georef": georef}))
    assert main(["report", str(out)]) == 0 and "not trusted" not in (out / "report.html").read_text()


@pytest.mark.skipif(not (DEMO / "images").is_dir(), reason="scenes/demo is not rendered here")
def test_run_passes_strict_georef_on(tmp_path, monkeypatch):
    import debris_twin.cli.main as cli

    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(list(argv)) or 0)
    for extra, expected in (([], False), (["--strict-georef"], True)):
        calls.clear()
        args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(tmp_path / f"w{expected}"),
                                              "--truth-labels", str(DEMO / "truth" / "labels"), "--no-render"]
                                             + extra)  # fmt: skip
        assert args.func(args) == 0
        assert calls[0][0] == "reconstruct" and ("--strict-georef" in calls[0]) is expected
