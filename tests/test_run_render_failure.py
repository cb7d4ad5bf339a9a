"""The render is a view, not a gate: a render that dies leaves export and report, which say why.

The reconstruction and the projection are stand-ins (the shipped labelled demo cloud is the
projection's output); measure, risk, export and report are the real stages, and the render is a
real process that the system kills the way the out-of-memory killer does.
"""

import io
import json
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo"
# A one-pixel PNG: what a render left from an earlier run looks like to the report.
PNG = bytes.fromhex("89504e470d0a1a0a0000000d4948445200000001000000010806000000"
                    "1f15c4890000000d4944415478da63f8cfc0f01f0005000201a5c5f5b80000000049454e44ae426082")  # fmt: skip


def _run_with(tmp_path, monkeypatch, render):
    """`run` with stand-ins for reconstruct and project, and `render` in place of the render process."""
    import debris_twin.cli.main as cli
    import debris_twin.pipeline.runner as cli_run

    real_main = cli.main
    work = tmp_path / "w"
    calls = []

    def stage(argv):
        calls.append(argv[0])
        if argv[0] == "reconstruct":
            (work / "sparse").mkdir(parents=True, exist_ok=True)
            (work / "dense").mkdir(exist_ok=True)
            (work / "dense" / "fused.ply").write_bytes(b"stand-in")
            return 0
        if argv[0] == "project":
            shutil.copy(ROOT / "scenes" / "demo_labelled.ply", work / "labelled.ply")
            return 0
        return real_main(argv)

    def fake_process(command):
        assert command[1:3] == ["-m", "debris_twin_extension.addon.render_cli"]
        calls.append("render")
        return render(command)

    monkeypatch.setattr(cli, "main", stage)
    monkeypatch.setattr(cli_run, "_code_digest", lambda: "this version")  # the rerun is of the same code
    monkeypatch.setattr(cli_run, "_run_process", fake_process)
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(work), "--truth-labels",
                                          str(DEMO / "truth" / "labels")])  # fmt: skip
    return work, calls, args


KILLED = [sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"]


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="no SIGKILL here")
def test_a_killed_render_still_gives_export_and_report_which_say_why(tmp_path, monkeypatch, capsys):
    from debris_twin.pipeline.runner import _run_process

    work, calls, args = _run_with(tmp_path, monkeypatch, lambda command: _run_process(KILLED))
    (work / "renders").mkdir(parents=True)
    (work / "renders" / "oblique_class.png").write_bytes(PNG)  # from an earlier run: not to be shown
    assert args.func(args) == 0
    captured = capsys.readouterr()
    assert calls == ["reconstruct", "project", "measure", "risk", "render", "export", "report"]
    # In words, not as an exit number, with the memory in use at the time and what to try.
    warning = re.search(r"warning: the render stage failed: (.*); going on to export and report", captured.err)
    assert warning, captured.err
    assert "killed by the system (SIGKILL), probably for lack of memory" in warning.group(1)
    assert re.search(r"\d+\.\d GB of the machine's \d+\.\d GB in use at the time", warning.group(1))
    assert "try --memory or a smaller --dense-size" in warning.group(1) and "-9" not in warning.group(1)
    state = json.loads((work / "run.json").read_text())
    assert state["renders_missing"].startswith("the render stage failed: it was killed by the system")
    assert "render" not in state["stages"] and {"export", "report"} <= set(state["stages"])
    assert state["stage_memory"]["measure"]["peak_memory_gb"] > 0  # each stage's peak is recorded
    assert (work / "site.laz").is_file() and (work / "objects.geojson").is_file()
    assert "note: no renders in" in captured.out and "killed by the system" in captured.out
    page = (work / "report.html").read_text()
    assert "The site renders are missing:</b> the render stage failed: it was killed by the system" in page
    assert "alt='site overview'" not in page  # the earlier run's render is not passed off as this one's

    # Asked not to render, a rerun that makes the exports again does not pass the old failure on to them.
    (work / "site.laz").unlink()
    args.render = False
    calls.clear()
    assert args.func(args) == 0
    assert calls == ["export", "report"]
    assert "note: no renders in" not in capsys.readouterr().out
    assert "renders are missing" not in (work / "report.html").read_text()
    args.render = True

    # Fixed (memory freed): the rerun tries the render again, and the report has it and no word of a failure.
    def renders(command):
        out = Path(command[command.index("-o") + 1])
        out.mkdir(exist_ok=True)
        (out / "oblique_class.png").write_bytes(PNG)
        return 0, ""

    monkeypatch.setattr(sys.modules["debris_twin.pipeline.runner"], "_run_process",
                        lambda command: calls.append("render") or renders(command))  # fmt: skip
    calls.clear()
    assert args.func(args) == 0
    assert calls == ["render", "export", "report"]
    page = (work / "report.html").read_text()
    assert "renders are missing" not in page and "alt='site overview'" in page
    assert "renders_missing" not in json.loads((work / "run.json").read_text())


def test_a_render_that_stops_on_an_error_gives_its_own_words(tmp_path, monkeypatch, capsys):
    from debris_twin.pipeline.runner import _run_process

    failing = [sys.executable, "-c", "import sys; print('Fra:1 rendering', flush=True); "
               "print('render_heatmaps: error: risk.ply: no per-point ke_cat1', file=sys.stderr); sys.exit(2)"]
    work, calls, args = _run_with(tmp_path, monkeypatch, lambda command: _run_process(failing))
    assert args.func(args) == 0
    err = capsys.readouterr().err
    assert "render_heatmaps: error: risk.ply: no per-point ke_cat1\n" in err  # passed on as it came
    state = json.loads((work / "run.json").read_text())
    assert state["renders_missing"] == ("the render stage failed: it stopped with exit code 2 (render_heatmaps: "
                                        "error: risk.ply: no per-point ke_cat1)")  # fmt: skip
    assert "no per-point ke_cat1" in (work / "report.html").read_text()


def test_a_failing_stage_other_than_the_render_still_stops_the_run(tmp_path, monkeypatch):
    from debris_twin.errors import DebrisTwinError

    work, calls, args = _run_with(tmp_path, monkeypatch, lambda command: (0, ""))
    monkeypatch.setattr("debris_twin.cli.measure.run", lambda a: 4)
    with pytest.raises(DebrisTwinError, match=r"stage measure failed: it stopped with exit code 4; fix it and rerun"):
        args.func(args)
    assert calls == ["reconstruct", "project", "measure"]


@pytest.mark.parametrize(("code", "words"), [
    (-9, "killed by the system (SIGKILL), probably for lack of memory: 14.8 GB of the machine's 15.6 GB in use at "
         "the time, 11.2 GB of it this stage's; try --memory or a smaller --dense-size"),
    (-11, "it crashed (SIGSEGV)"),
    (-15, "it was stopped by a signal (SIGTERM)"),
    (1, "it stopped with exit code 1"),
])  # fmt: skip
def test_how_a_stage_ended_is_said_in_words(code, words):
    from debris_twin.pipeline.runwatch import GB, MemoryWatch, describe_exit

    watch = MemoryWatch()
    watch.machine_peak, watch.machine_total, watch.stage_peak = 14.8 * GB, 15.6 * GB, 11.2 * GB
    assert words in describe_exit(code, watch)


def test_the_memory_watch_counts_the_stages_worker_processes():
    from debris_twin.pipeline.runwatch import GB, MemoryWatch

    # A child holding 200 MB: a figure from this process alone (ru_maxrss of self) would not see it.
    code = "b = bytearray(200 * 2**20); b[::4096] = b'x' * len(b[::4096]); import time; time.sleep(1.5)"
    with MemoryWatch(interval=0.1) as watch:
        subprocess.run([sys.executable, "-c", code], check=True)
    record = watch.record()
    own = watch.stage_peak
    assert record["peak_memory_gb"] >= 0.19 and own > 200 * 2**20
    assert 0 < record["machine_memory_in_use_gb"] <= watch.machine_total / GB
    # A peak of this process between two samples counts too, and the next stage starts from its own. In a
    # fresh process: in this one, memory freed by earlier tests can take the block without the RSS growing.
    probe = ("import numpy as np; from debris_twin.pipeline.runwatch import MemoryWatch\n"
             "with MemoryWatch(interval=60) as watch:\n    block = np.ones(300 * 2**20 // 8)\n    del block\n"
             "with MemoryWatch(interval=60) as after:\n    pass\n"
             "print(watch.stage_peak, after.stage_peak)")  # fmt: skip
    peaks = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split()
    peak, after_peak = (float(v) for v in peaks)
    if Path("/proc/self/clear_refs").exists():
        assert peak > 300 * 2**20 and after_peak < peak - 250 * 2**20


def test_progress_to_a_log_is_a_line_every_few_percent():
    from tqdm import tqdm

    from debris_twin.pipeline.runwatch import LineProgress

    log = io.StringIO()
    stream = LineProgress(log, step=5)
    for _ in tqdm(range(400), desc="stereo", file=stream, mininterval=0, leave=False):
        pass
    print("a warning of the stage", file=stream)
    for _ in tqdm(range(10), desc="stereo", file=stream, mininterval=0):  # a second bar of the same name
        pass
    stream.finish()
    text = log.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    first = [int(m) for line in lines[:lines.index("a warning of the stage")]
             for m in re.findall(r"^stereo:\s+(\d+)%", line)]  # fmt: skip
    # From 0 to 100 in steps of about 5, each percentage once: not 400 redraws.
    assert first[0] == 0 and first[-1] == 100 and 19 <= len(first) <= 22
    assert all(5 <= b - a <= 6 for a, b in zip(first, first[1:], strict=False))
    second = [line for line in lines[lines.index("a warning of the stage") + 1 :] if line.startswith("stereo")]
    assert second[0].startswith("stereo:   0%") and second[-1].startswith("stereo: 100%") and len(second) == 11
    # What else code asks of stderr (its bytes buffer, its error handling) is the stream's own.
    text_stream = io.TextIOWrapper(io.BytesIO(), encoding="utf-8")
    assert LineProgress(text_stream).buffer is text_stream.buffer and LineProgress(text_stream).isatty()


def test_stacked_bars_each_give_their_own_lines_once():
    from tqdm import tqdm

    from debris_twin.pipeline.runwatch import LineProgress

    log = io.StringIO()
    stream = LineProgress(log, step=10)
    outer = tqdm(total=4, desc="reconstruct", file=stream, mininterval=0)
    for _ in range(4):
        # reconstruct's bar stays while the stereo's draws below it (position 1: "\n" and cursor moves)
        for _ in tqdm(range(50), desc="stereo", file=stream, mininterval=0, leave=False, position=1):
            outer.refresh()
        outer.update()
    outer.close()
    lines = log.getvalue().splitlines()
    stereo = [int(m) for line in lines for m in re.findall(r"^stereo:\s+(\d+)%", line)]
    # Four series of 0, 10, .., 100, each percentage once per series.
    assert len(stereo) == 4 * 11 and stereo[:11] == list(range(0, 101, 10)), stereo
    assert [int(m) for line in lines for m in re.findall(r"^reconstruct:\s+(\d+)%", line)] == [0, 25, 50, 75, 100]
    # A redraw ended by the line feed that moves to a stacked bar's line is a redraw, not a last state:
    # the same percentage again, seconds later, is not written again (seen in a demo run's log).
    log = io.StringIO()
    stream = LineProgress(log, step=5)
    for elapsed, done in ((15, 5), (27, 5), (32, 9), (47, 9)):
        stream.write(f"\n\rstereo:  {100 * done // 30}%|##   | {done}/30 [00:{elapsed}<00:57,  2.32s/view]\x1b[A")
    stream.finish()
    assert [line.split("|")[0] for line in log.getvalue().splitlines()] == ["stereo:  16%", "stereo:  30%"]


def test_run_says_each_stage_and_its_time_and_draws_bars_when_logged(tmp_path, monkeypatch, capsys):
    work, calls, args = _run_with(tmp_path, monkeypatch, lambda command: (0, ""))
    args.render = False
    assert args.func(args) == 0
    captured = capsys.readouterr()
    for number, name in ((1, "reconstruct"), (4, "measure"), (8, "report")):
        assert re.search(rf"^\[{number}/8\] {name}: done in \d+\.\d s", captured.out, re.M), captured.out
    # stderr is captured here, not a terminal: the measuring bars come as lines, none redrawn.
    assert re.search(r"^measure plywood: +\d+%\|", captured.err, re.M) and "\r" not in captured.err
