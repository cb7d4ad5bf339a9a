"""`pip install .` gives a working product: the wheel, installed into a fresh virtual environment
outside the checkout, runs `debris-twin run` end to end on the tiny site, render included.

The fresh environment borrows the checkout environment's third-party packages through a path
file (reinstalling pycolmap, onnxruntime and bpy would take minutes and the network); path files
in a borrowed folder are not read, so the checkout's editable install of debris-twin is not seen.
What is imported from the checkout instead of the wheel fails the test.
"""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                            str(out), str(ROOT)], capture_output=True, text=True, timeout=600)  # fmt: skip
    assert built.returncode == 0, built.stderr[-3000:]
    (path,) = out.glob("debris_twin-*.whl")
    return path


def test_the_wheel_holds_every_package_and_its_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for package_root, install_root in (("core", "debris_twin"), ("core", "debris_twin_extension/core"),
                                       ("addon", "debris_twin_extension/addon")):  # fmt: skip
        for module in (ROOT / package_root).rglob("*.py"):
            relative = module.relative_to(ROOT / package_root).as_posix()
            assert f"{install_root}/{relative}" in names, f"{relative} of {package_root}/ is not in the wheel"
    assert {"debris_twin/data/classes.toml", "debris_twin/models/segmenter.onnx",
            "debris_twin_extension/core/data/saffir_simpson.toml", "debris_twin_extension/__init__.py",
            "debris_twin_extension/addon/site/textures/grass.jpg"} <= names  # fmt: skip
    assert not [n for n in names if n.startswith(("tests/", "scripts/", "scenes/")) or "segnet" in n]


def test_an_installed_wheel_runs_the_tiny_site_with_renders(wheel, tmp_path):
    pytest.importorskip("bpy")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    purelib = Path(sysconfig.get_path("purelib", vars={"base": str(venv), "platbase": str(venv)}))
    (purelib / "borrowed.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    python = venv / "bin" / "python"
    installed = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q",
                                str(wheel)], capture_output=True, text=True, timeout=600)  # fmt: skip
    assert installed.returncode == 0, installed.stderr[-3000:]
    where = subprocess.run([str(python), "-c", "import debris_twin, debris_twin_extension.addon.render_cli as r; "
                            "print(debris_twin.__file__); print(r.__file__)"], capture_output=True, text=True,
                           cwd=tmp_path, timeout=120)  # fmt: skip
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(venv)) for line in where.stdout.split()), where.stdout

    sitedir = tmp_path / "site"
    rendered = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_site.py"), str(ROOT / "scenes" /
                               "tiny.toml"), "-o", str(sitedir), "--quiet"], capture_output=True, text=True,
                              timeout=900)  # fmt: skip
    assert rendered.returncode == 0, rendered.stderr[-2000:]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["HOME"] = str(tmp_path)
    work = tmp_path / "work"
    run = subprocess.run([str(venv / "bin" / "debris-twin"), "run", str(sitedir / "images"), "-o", str(work),
                          "--truth-labels", str(sitedir / "truth" / "labels")], capture_output=True, text=True,
                         cwd=tmp_path, env=env, timeout=1200)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    state = json.loads((work / "run.json").read_text())
    assert "renders_missing" not in state, state.get("renders_missing")
    assert list(state["stages"]) == ["reconstruct", "project", "measure", "risk", "render", "export", "report"]
    renders = json.loads((work / "renders" / "renders.json").read_text())
    assert renders["points"]["drawn"] > 1000
    assert len(list((work / "renders").glob("*.png"))) >= 2
    assert (work / "report.html").stat().st_size > 10_000 and (work / "site.laz").is_file()
