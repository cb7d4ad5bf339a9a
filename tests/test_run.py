"""The whole chain on the shipped demo site with its true labels, checked against the site's truth."""

import json
from pathlib import Path

import laspy
import pytest

from debris_twin.cli.main import main
from debris_twin.io.plyio import read_ply

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    work = tmp_path_factory.mktemp("run") / "work"
    args = ["run", str(DEMO / "images"), "-o", str(work), "--truth-labels", str(DEMO / "truth" / "labels"),
            "--no-render"]  # fmt: skip
    assert main(args) == 0
    return work, args


def test_run_finds_every_object_and_measures_the_stacks(run_dir, capsys):
    work, _ = run_dir
    assert main(["evaluate", str(work), str(DEMO)]) == 0
    result = json.loads((work / "evaluation.json").read_text())
    assert result["summary"] == {**result["summary"], "matched": 12, "missed": 0, "false": 0}
    # GPS alone (0.5 m noise per photo) fixes the scale to about 1 %; control points do better.
    assert abs(result["scale_error"]) < 0.02
    # Objects are paired after the camera similarity, so what is left of their distance is the
    # measuring's (seen: median 0.15 m), not the GPS's 0.8 m offset of the whole run.
    assert sorted(o["distance_m"] for o in result["objects"])[len(result["objects"]) // 2] < 0.3
    assert result["label_accuracy"] > 0.95
    # The stated volume errors hold (seen: 8 of the 9 objects of 0.1 m3 or more within two sigma; the
    # toilet whose roof and walls the stereo misses is not).
    assert result["summary"]["stated_error"]["within_2_sigma"] >= 0.75, result["summary"]
    # The labels are paired with the truth's points after the camera similarity: with only the
    # objects' offset taken out, the 1 % scale error left 6 % of the points within 10 cm of one.
    assert result["label_alignment"] == "camera similarity"
    assert result["points_compared_share"] > 0.4, result["points_compared_share"]
    # Seen 0.81 with true masks: what the projection loses at outlines and on the stereo's smear.
    assert result["debris_label_iou_mean"] > 0.7, result["label_iou"]
    for obj in result["objects"]:
        if obj["class"] == "plywood":  # every stack here is 0.5 m3 or more
            # The measuring's error, apart from the GPS's scale (checked above): seen -2.2 to +2.6 %
            # (the noise-wide band costs the demo's stacks 1 to 3 points); 5 % leaves room for the
            # stereo's scatter. As measured, the run's scale (1.1 to 1.3 % small) adds -3 to -4 % in
            # volume, which put a stack at -6.2 % against the 6 % this test had on the raw volumes.
            assert abs(obj["volume_error_true_scale"]) < 0.05, obj
            assert abs(obj["volume_error"]) < 0.09, obj


def test_debris_csv_puts_the_objects_on_the_map_within_half_a_metre(run_dir):
    # debris.csv's own latitude and longitude, taken into the site's frame through the camera similarity
    # (the GPS's error of the whole run): where a GIS user of the table would find each object.
    work, _ = run_dir
    assert main(["evaluate", str(work), str(DEMO)]) == 0
    result = json.loads((work / "evaluation.json").read_text())
    distances = {o["truth"]: o["map_distance_m"] for o in result["objects"]}
    assert len(distances) == 12 and result["summary"]["max_map_distance_m"] == max(distances.values())
    # What is left is the measuring's offset (distance_m, from the local x, y), which the table's map
    # columns carry over to the millimetre. An object found only in part has its centre where that part
    # is: seen 0.42 and 0.48 m for the girder found at -24 %; the wholly found ones within 0.3 m.
    whole = {o["truth"]: o["map_distance_m"] for o in result["objects"] if abs(o["volume_error_true_scale"]) < 0.2}
    assert len(whole) >= 6 and max(whole.values()) < 0.5, distances
    for obj in result["objects"]:
        assert abs(obj["map_distance_m"] - obj["distance_m"]) < 0.002, obj


def test_run_records_itself_and_resumes(run_dir, capsys):
    work, args = run_dir
    state = json.loads((work / "run.json").read_text())
    assert set(state["timings"]) == {"reconstruct", "project", "measure", "risk", "export", "report"}
    assert len(state["input_checksums"]) == 30 and state["labels"] == "truth"
    assert state["versions"]["debris-twin"] and state["peak_memory_mib"] > 0
    capsys.readouterr()
    assert main(args) == 0
    assert capsys.readouterr().out.count("up to date") == 6


def test_a_work_folder_copied_elsewhere_resumes(run_dir, tmp_path, capsys):
    import shutil

    work, _ = run_dir
    # A plain copy: new paths and new modification times for everything, images and labels too.
    copy = tmp_path / "elsewhere" / "work"
    shutil.copytree(work, copy, copy_function=shutil.copyfile, symlinks=True)
    images = shutil.copytree(DEMO / "images", tmp_path / "images", copy_function=shutil.copyfile)
    labels = shutil.copytree(DEMO / "truth" / "labels", tmp_path / "labels", copy_function=shutil.copyfile)
    capsys.readouterr()
    assert main(["run", str(images), "-o", str(copy), "--truth-labels", str(labels), "--no-render"]) == 0
    assert capsys.readouterr().out.count("up to date") == 6
    assert (copy / "debris.csv").read_bytes() == (work / "debris.csv").read_bytes()
    # A changed input (one label image) runs its stage and every stage after it, not the ones before.
    import cv2

    first = sorted(labels.glob("*.png"))[0]
    label = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
    label[0, 0] = 0 if label[0, 0] else 1
    cv2.imwrite(str(first), label)
    assert main(["run", str(images), "-o", str(copy), "--truth-labels", str(labels), "--no-render"]) == 0
    out = capsys.readouterr().out
    assert out.count("up to date") == 1 and "reconstruct: up to date" in out, out


def test_stage_keys_follow_contents_not_places(tmp_path):
    from debris_twin.pipeline.provenance import content_stamp as _stamp
    from debris_twin.pipeline.provenance import portable as _portable

    a, b = tmp_path / "a", tmp_path / "b"
    for folder in (a, b):
        (folder / "sub").mkdir(parents=True)
        (folder / "sub" / "x.png").write_bytes(b"same")
    cache: dict = {}
    assert _stamp([a], cache) == _stamp([b], cache) == [[("sub/x.png", cache[str((a / "sub" / "x.png").resolve())][2])]]
    (b / "sub" / "x.png").write_bytes(b"other")
    assert _stamp([a], cache) != _stamp([b], cache)
    (b / "sub" / "y.png").write_bytes(b"same")
    assert len(_stamp([b], cache)[0]) == 2
    places = {"<workdir>": a, "<labels>": a / "sub"}
    assert _portable(["measure", str(a / "labelled.ply"), "-o", str(a), str(a / "sub"), str(a) + "x"], places) == [
        "measure", "<workdir>/labelled.ply", "-o", "<workdir>", "<labels>", str(a) + "x"]


def test_run_exports_read_back(run_dir):
    work, _ = run_dir
    risk = read_ply(work / "risk.ply")
    las = laspy.read(work / "site.laz")
    assert las.header.point_count == len(risk)
    geojson = json.loads((work / "objects.geojson").read_text())
    assert len(geojson["features"]) == 12
    assert (work / "report.html").stat().st_size > 10_000


def test_run_refuses_a_folder_without_images_and_an_unwritable_workdir(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["run", str(tmp_path / "empty"), "-o", str(tmp_path / "w"), "--truth-labels", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no images" in err and str(tmp_path / "empty") in err
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    labels = str(DEMO / "truth" / "labels")
    code = main(["run", str(DEMO / "images"), "-o", str(blocker / "work"), "--truth-labels", labels])
    err = capsys.readouterr().err.strip()
    assert code == 3 and err.count("\n") == 0 and str(blocker) in err, err


def test_full_disk_then_interruption_keep_what_was_written_and_resume(run_dir, monkeypatch, capsys):
    # Last in this file: it reruns stages in the shared work folder and leaves it whole again.
    import errno

    import debris_twin.cli.measure
    import debris_twin.io.atomic

    work, args = run_dir
    state = json.loads((work / "run.json").read_text())
    del state["stages"]["measure"]  # as after a change to measure: it and everything after it run again
    (work / "run.json").write_text(json.dumps(state, indent=2))
    before = {name: (work / name).read_bytes() for name in ("debris.csv", "measured.ply", "run.json")}

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(debris_twin.io.atomic.os, "fsync", no_space)
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "disk full" in err and "stage measure failed" in err and "Traceback" not in err
    monkeypatch.undo()
    for name, data in before.items():
        assert (work / name).read_bytes() == data, name  # untouched, not half-written
    assert not list(work.glob(".*.tmp"))

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(debris_twin.cli.measure, "run", interrupted)
    assert main(args) == 130
    monkeypatch.undo()
    capsys.readouterr()
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "reconstruct: up to date" in out and "project: up to date" in out and "measure: up to date" not in out
    assert (work / "debris.csv").read_bytes() == before["debris.csv"]


def test_run_passes_the_reconstruction_options_on(tmp_path, monkeypatch):
    import debris_twin.cli.main as cli

    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(list(argv)) or 0)
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--truth-labels",
                                      str(DEMO / "truth" / "labels"), "--no-render", "--dense-size", "1120",
                                      "--mapper", "global", "--max-image-size", "1200", "--workers", "3",
                                      "--mvs-sources", "6", "--mvs-agree", "2", "--mvs-edge-sources", "2"])  # fmt: skip
    assert args.func(args) == 0
    reconstruct = calls[0]
    assert reconstruct[0] == "reconstruct"
    for flag, value in (("--dense-size", "1120"), ("--mapper", "global"), ("--max-image-size", "1200"),
                        ("--workers", "3"), ("--mvs-sources", "6"), ("--mvs-agree", "2"), ("--mvs-edge-sources", "2")):
        assert reconstruct[reconstruct.index(flag) + 1] == value
    assert [c[0] for c in calls] == ["reconstruct", "project", "measure", "risk", "export", "report"]


def _stages_that_write_their_outputs(work, labels, calls):
    """A stand-in for the stage commands: each records its name and writes what it leaves (run.OUTPUTS),
    with contents that say who wrote them."""
    import debris_twin.pipeline.runner as cli_run

    def stage(argv):
        calls.append(argv[0])
        for path in cli_run.OUTPUTS[argv[0]](work, labels):
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.suffix:
                path.write_text(argv[0])
            else:
                path.mkdir(exist_ok=True)
        return 0

    return stage


def test_stages_rerun_on_new_code_and_on_changed_outputs(tmp_path, monkeypatch):
    import debris_twin.cli.main as cli
    import debris_twin.pipeline.runner as cli_run

    work, labels = tmp_path / "w", DEMO / "truth" / "labels"
    calls = []

    monkeypatch.setattr(cli, "main", _stages_that_write_their_outputs(work, labels, calls))
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(work), "--truth-labels", str(labels),
                                          "--no-render"])  # fmt: skip

    def rerun():
        calls.clear()
        assert args.func(args) == 0
        return list(calls)

    everything = ["reconstruct", "project", "measure", "risk", "export", "report"]
    assert rerun() == everything and rerun() == []
    (work / "site.laz").write_text("edited by hand")  # an output changed since: its stage runs, and the later ones
    assert rerun() == ["export", "report"]
    monkeypatch.setattr(cli_run, "_code_digest", lambda: "another version")
    assert rerun() == everything


def test_run_keeps_an_imported_reconstruction(tmp_path, monkeypatch):
    """A site brought in by import-reconstruction enters at segment: run must not replace the user's own
    reconstruction with a new one, must say so, and must chain on what was imported."""
    import debris_twin.cli.main as cli
    from debris_twin.errors import InputError

    work, labels = tmp_path / "w", DEMO / "truth" / "labels"
    (work / "sparse").mkdir(parents=True)
    (work / "sparse" / "images.bin").write_bytes(b"their model")
    (work / "dense").mkdir()
    (work / "dense" / "fused.ply").write_bytes(b"their cloud")
    recon = {"imported": {"model": "/data/odm/opensfm", "cloud": "/data/odm/model.laz"}, "georef": {}}
    (work / "reconstruction.json").write_text(json.dumps(recon))
    calls = []

    monkeypatch.setattr(cli, "main", _stages_that_write_their_outputs(work, labels, calls))
    parse = cli.build_parser().parse_args

    def rerun(*extra):
        calls.clear()
        args = parse(["run", str(DEMO / "images"), "-o", str(work), "--truth-labels", str(labels), "--no-render",
                      *extra])  # fmt: skip
        assert args.func(args) == 0
        return list(calls)

    after = ["project", "measure", "risk", "export", "report"]
    assert rerun() == after and rerun() == []
    assert (work / "dense" / "fused.ply").read_bytes() == b"their cloud"
    state = json.loads((work / "run.json").read_text())
    assert state["stages"]["reconstruct"]["imported"] and state["timings"]["reconstruct"] == 0.0
    (work / "dense" / "fused.ply").write_bytes(b"their denser cloud")  # imported again
    assert rerun() == after
    with pytest.raises(InputError, match=r"reconstruction.json: .*import-reconstruction, and --gcp "):
        rerun("--gcp", str(tmp_path / "gcp_list.txt"))
    (work / "dense" / "fused.ply").unlink()
    with pytest.raises(InputError, match=r"fused.ply: the reconstruction imported here has no dense cloud"):
        rerun()
    assert calls == []


def test_run_passes_the_segment_size_on_and_checks_it_first(tmp_path, monkeypatch):
    import debris_twin.cli.main as cli
    from debris_twin.errors import InputError

    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(list(argv)) or 0)
    parse = cli.build_parser().parse_args
    args = parse(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--no-render", "--segment-size", "1280"])
    assert args.func(args) == 0
    (segment,) = [c for c in calls if c[0] == "segment"]
    assert segment[segment.index("--size") + 1] == "1280"
    calls.clear()
    args = parse(["run", str(DEMO / "images"), "-o", str(tmp_path / "v"), "--no-render", "--segment-size", "8"])
    with pytest.raises(InputError, match="--segment-size 8"):
        args.func(args)
    assert calls == []  # refused before the reconstruction, not after it


def test_run_segments_at_the_scale_of_the_models_calibration_by_default(tmp_path, monkeypatch):
    import debris_twin.cli.main as cli

    calls = []
    unscaled = {"value": False}

    def stage(argv):
        calls.append(list(argv))
        if argv[0] == "reconstruct":  # what the reconstruction leaves for the stages after it
            georef = {"unscaled": unscaled["value"], "gsd": {"per_pixel": 0.0304445, "image_size": 800}}
            (Path(argv[argv.index("-o") + 1]) / "reconstruction.json").write_text(json.dumps({"georef": georef}))
        return 0

    monkeypatch.setattr(cli, "main", stage)
    parse = cli.build_parser().parse_args

    def segment_call(*extra):
        calls.clear()
        work = tmp_path / f"w{len(list(tmp_path.iterdir()))}"
        args = parse(["run", str(DEMO / "images"), "-o", str(work), "--no-render", *extra])
        assert args.func(args) == 0
        (segment,) = [c for c in calls if c[0] == "segment"]
        return segment

    segment = segment_call()
    assert segment[segment.index("--ground-sample") + 1] == "0.03044" and "--size" not in segment
    segment = segment_call("--segment-size", "model")
    assert "--ground-sample" not in segment and "--size" not in segment
    unscaled["value"] = True  # no metric ground sample: the model's own size
    assert "--ground-sample" not in segment_call()


def test_evaluate_refuses_a_site_whose_render_was_interrupted(run_dir, tmp_path, capsys):
    work, _ = run_dir
    site = tmp_path / "site"
    (site / "truth").mkdir(parents=True)
    (site / "images").mkdir()
    record = json.loads((DEMO / "truth" / "site.json").read_text())
    (site / "truth" / "objects.json").write_bytes((DEMO / "truth" / "objects.json").read_bytes())
    for name in sorted(p.name for p in (DEMO / "images").glob("*.jpg"))[:12]:  # stopped after 12 of 30 photos
        (site / "images" / name).write_bytes((DEMO / "images" / name).read_bytes())
    del record["complete"]  # as make_site leaves it until the last view is done
    (site / "truth" / "site.json").write_text(json.dumps(record))
    before = (work / "evaluation.json").read_bytes() if (work / "evaluation.json").is_file() else None
    capsys.readouterr()
    assert main(["evaluate", str(work), str(site)]) == 2
    err = capsys.readouterr().err
    assert "the site's render is not finished (12 of 30 photos)" in err
    after = (work / "evaluation.json").read_bytes() if (work / "evaluation.json").is_file() else None
    assert after == before  # the run's last evaluation is left as it was
    record["complete"] = True
    (site / "truth" / "site.json").write_text(json.dumps(record))
    assert main(["evaluate", str(work), str(site)]) == 0


def test_a_second_run_in_the_same_work_folder_is_refused(tmp_path, monkeypatch):
    import fcntl
    import subprocess
    import sys

    import debris_twin.cli.main as cli
    from debris_twin.errors import InputError

    work = tmp_path / "w"
    work.mkdir()
    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(argv[0]) or 0)
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(work), "--truth-labels",
                                          str(DEMO / "truth" / "labels"), "--no-render"])  # fmt: skip
    # Another process holds the folder, as a run still going would.
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time\n"
                               f"f = open({str(work / '.run.lock')!r}, 'a+'); fcntl.flock(f, fcntl.LOCK_EX)\n"
                               "f.seek(0); f.truncate(); f.write('4242'); f.flush(); print('held', flush=True)\n"
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(InputError, match=r"another debris-twin run is working in this folder \(process 4242\)"):
            args.func(args)
        assert calls == [] and not (work / "run.json").exists()
    finally:
        holder.kill()
        holder.wait()
    # The holder was killed without a word: its lock went with it, and the lock file left behind blocks nothing.
    assert args.func(args) == 0 and calls[0] == "reconstruct"
    with open(work / ".run.lock") as handle:  # and a finished run lets go of it
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    # A file system that cannot lock (some network mounts say ENOLCK) must not stop every run there.
    import errno

    def no_locks(*_):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    calls.clear()
    assert args.func(args) == 0 and calls[0] == "reconstruct"  # it ran, unguarded


def test_evaluate_refuses_a_run_of_another_site(run_dir, tmp_path, capsys):
    """Photos are named 0000.jpg.. on every synthetic site: the cameras, not the names, say whether a run is
    of this site. Here the site's true poses are dealt out to other names, as a different flight's would;
    then a bad run of the site is imitated, two cameras 20 m off, which must still be evaluated."""
    import re
    import shutil

    work, _ = run_dir
    site = tmp_path / "site"
    shutil.copytree(DEMO / "truth", site / "truth")
    images_txt = site / "truth" / "cameras" / "images.txt"
    original = images_txt.read_text().splitlines()
    poses = [i for i, line in enumerate(original) if line and not line.startswith("#") and line.endswith(".jpg")]
    names = [original[i].rsplit(" ", 1)[1] for i in poses]

    def write(lines):
        images_txt.write_text("\n".join(lines) + "\n")

    dealt = list(original)
    for i, name in zip(poses, names[7:] + names[:7], strict=True):
        dealt[i] = original[i].rsplit(" ", 1)[0] + " " + name
    write(dealt)
    capsys.readouterr()
    assert main(["evaluate", str(work), str(site)]) == 2
    err = capsys.readouterr().err
    fits = re.search(r"its cameras do not fit .*: (\d+) of the 30 photos .* is it a run of this site\?", err)
    assert fits and int(fits.group(1)) < 15, err
    lost = list(original)
    for i in (poses[3], poses[17]):
        fields = lost[i].split()
        fields[5] = repr(float(fields[5]) + 20.0)  # TX: the camera's centre moves 20 m
        lost[i] = " ".join(fields)
    write(lost)
    assert main(["evaluate", str(work), str(site)]) == 0
    summary = json.loads((work / "evaluation.json").read_text())["summary"]
    assert summary["matched"] == 12 and summary["false"] == 0


def test_run_checks_the_model_and_the_labels_before_the_reconstruction(tmp_path, monkeypatch):
    import debris_twin.cli.main as cli
    from debris_twin.errors import InputError

    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(argv[0]) or 0)
    (tmp_path / "model.onnx").write_text("not a network")
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--no-render",
                                          "--model", str(tmp_path / "model.onnx")])  # fmt: skip
    with pytest.raises(InputError, match=r"model.onnx: not a loadable ONNX model"):
        args.func(args)
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "IMG_0001.png").write_bytes((DEMO / "truth" / "labels" / "0000.png").read_bytes())
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--no-render",
                                          "--truth-labels", str(tmp_path / "labels")])  # fmt: skip
    with pytest.raises(InputError, match=r"labels: no label image for any of the 30 photos .* such as 0000.png"):
        args.func(args)
    assert calls == []  # refused before minutes of reconstruction, not after them
