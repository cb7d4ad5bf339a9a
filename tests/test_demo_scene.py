"""The shipped demo cloud is what its script makes, and measures to its known truth."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

from debris_twin.io.plyio import read_ply
from debris_twin.io.tables import load_classes
from debris_twin.stages.measure import measure_cloud

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo_labelled.ply"


def test_shipped_demo_cloud_is_reproducible(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "scripts" / "make_demo_cloud.py"), "-o", str(tmp_path / "d.ply")],
                   check=True, capture_output=True)  # fmt: skip
    assert (tmp_path / "d.ply").read_bytes() == DEMO.read_bytes()
    assert (tmp_path / "d_truth.csv").read_text() == DEMO.with_name("demo_labelled_truth.csv").read_text()


def test_demo_measures_to_its_truth():
    cloud = read_ply(DEMO)
    with open(DEMO.with_name("demo_labelled_truth.csv"), newline="") as handle:
        truth = {int(r["true_instance"]): r for r in csv.DictReader(handle)}
    result = measure_cloud(cloud, load_classes())
    assert len(result.objects) == len(truth)
    seen = set()
    for obj in result.objects:
        members = cloud.points["true_instance"][result.instance == obj.id]
        true = truth[int(np.bincount(members + 1).argmax()) - 1]
        seen.add(true["true_instance"])
        assert obj.class_name == true["class"]
        envelope = float(true["envelope_volume_m3"])
        limit = 0.03 if envelope >= 0.5 else 0.10
        assert abs(obj.volume_m3 / envelope - 1) <= limit, (obj.class_name, obj.volume_m3, envelope)
    assert len(seen) == len(truth)
