"""The add-on's operator and panel for synthetic sites: register, run on tiny for one view, unregister."""

from __future__ import annotations

from pathlib import Path

import pytest

from sites import site_module

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parent.parent


def _ui():
    return site_module("site_ui")


def test_operator_builds_a_scene_and_renders_one_view(tmp_path):
    ui = _ui()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    ui.register()
    try:
        assert hasattr(bpy.types.Scene, "debris_twin_site")
        assert "DEBRIS_TWIN_PT_site" in dir(bpy.types)
        before = set(bpy.data.scenes.keys())
        result = bpy.ops.debris_twin.make_site(spec_path=str(ROOT / "scenes" / "tiny.toml"),
                                              site_dir=str(tmp_path / "site"), limit=1)  # fmt: skip
        assert result == {"FINISHED"}
        assert "tiny" in set(bpy.data.scenes.keys()) - before  # a new scene, the open file's kept
        assert sorted(p.name for p in (tmp_path / "site" / "images").iterdir()) == ["0000.jpg"]
        assert (tmp_path / "site" / "truth" / "labels" / "0000.png").is_file()
        # A bad spec is reported, not raised.
        bad = tmp_path / "bad.toml"
        bad.write_text("seed = -1\n")
        with pytest.raises(RuntimeError, match="seed"):
            bpy.ops.debris_twin.make_site(spec_path=str(bad), site_dir=str(tmp_path / "bad"))
    finally:
        ui.unregister()
        bpy.ops.wm.read_factory_settings(use_empty=True)
    assert not hasattr(bpy.types.Scene, "debris_twin_site")
