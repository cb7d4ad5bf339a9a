"""The work folder's names live in one place (pipeline/workdir.py): nothing else in the engine, the
add-on or the scripts spells one. File names are looked for in every string of the code; folder
names (common words, also keys of records) where a string is joined into a path."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from debris_twin.pipeline.workdir import DenseWorkspace, WorkDir, contract_names

ROOT = Path(__file__).resolve().parents[1]
WORKDIR_MODULE = ROOT / "core" / "pipeline" / "workdir.py"
CODE = sorted(p for folder in ("core", "addon", "scripts") for p in (ROOT / folder).rglob("*.py")
              if p != WORKDIR_MODULE)  # fmt: skip
NAMES = contract_names()
FILE_NAMES = sorted({v.split("{")[0] for v in NAMES.values() if "." in v or "{" in v} - {""})
# "images" is also a synthetic site's folder of photos, which is not a work folder.
FOLDER_NAMES = sorted({v for v in NAMES.values() if "." not in v and "{" not in v} - {DenseWorkspace.IMAGES})
PATH_CALLS = {"Path", "joinpath", "glob", "rglob", "with_name", "join"}
# Files of other tools' folders that share a work-folder file's name: (module, name).
FOREIGN = {("core/stages/import_odm.py", "reconstruction.json")}  # an ODM project's opensfm/ model


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def _path_operands(tree: ast.AST) -> set[int]:
    """Strings joined into a path: `x / "name"`, Path("name"), p.glob("name"), os.path.join(..., "name")."""
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            ids.update(id(side) for side in (node.left, node.right) if isinstance(side, ast.Constant))
        elif isinstance(node, ast.Call):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if name in PATH_CALLS:
                ids.update(id(a) for a in node.args if isinstance(a, ast.Constant))
    return ids


def spelled_names(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    docs, joined = _docstrings(tree), _path_operands(tree)
    found = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Constant) and isinstance(node.value, str)) or id(node) in docs:
            continue
        text = node.value
        for name in FILE_NAMES:
            if (path.relative_to(ROOT).as_posix(), name) in FOREIGN and text == name:
                continue
            if re.search(rf"(?<![\w.]){re.escape(name)}", text):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {name!r} in {text[:60]!r}")
        if id(node) in joined and text in FOLDER_NAMES:
            found.append(f"{path.relative_to(ROOT)}:{node.lineno}: folder {text!r} joined into a path")
    return found


def test_no_module_outside_workdir_spells_a_work_folder_name():
    assert len(CODE) > 60  # the scan sees the code
    found = [line for path in CODE for line in spelled_names(path)]
    assert not found, "work-folder names spelled outside pipeline/workdir.py:\n" + "\n".join(found)


def test_the_scan_finds_a_name_spelled_in_each_way(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text('"""Writes debris.csv (a docstring may say so)."""\n'
                      'a = work / "sparse"\n'
                      'b = f"{work}/risk.ply"\n'
                      'c = {"dense": 1}\n'
                      'd = root.glob("heatmap_cat*.png")\n', encoding="utf-8")  # fmt: skip
    relative = sample.relative_to(tmp_path)
    globals()["ROOT"], root = tmp_path, ROOT
    try:
        found = spelled_names(sample)
    finally:
        globals()["ROOT"] = root
    assert sorted(line.split(": ", 1)[1] for line in found) == [
        "'heatmap_cat' in 'heatmap_cat*.png'",
        "'risk.ply' in '/risk.ply'",
        "folder 'sparse' joined into a path",
    ], (relative, found)


@pytest.mark.parametrize(("attribute", "relative"), [
    ("fused", "dense/fused.ply"), ("debris_table", "debris.csv"), ("segment_record", "masks/segment.json"),
    ("renders_record", "renders/renders.json"), ("geo_origin", "sparse/geo_origin.json"), ("run_lock", ".run.lock"),
])  # fmt: skip
def test_paths_are_inside_the_folder(tmp_path, attribute, relative):
    assert getattr(WorkDir(tmp_path), attribute) == tmp_path / relative


def test_dense_workspace_is_colmaps_layout(tmp_path):
    dense = WorkDir(tmp_path).dense
    assert isinstance(dense, DenseWorkspace)
    assert dense.depth_maps == tmp_path / "dense" / "stereo" / "depth_maps"
    assert dense.sparse == tmp_path / "dense" / "sparse" and dense.images == tmp_path / "dense" / "images"


def test_heatmaps_by_category_and_the_ones_there(tmp_path):
    work = WorkDir(tmp_path)
    assert work.heatmap(3) == tmp_path / "heatmap_cat3.png"
    for path in (work.heatmap(1), work.heatmap(5), work.heatmap_ke, tmp_path / "other.png"):
        path.write_bytes(b"")
    assert [p.name for p in work.heatmaps()] == ["heatmap_cat1.png", "heatmap_cat5.png", "heatmap_ke.png"]
