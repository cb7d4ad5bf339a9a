"""The work folder: every file and folder that `debris-twin` reads or writes in one, named once.

A work folder is the contract between the stages (docs/commands.md lists who writes and who reads
each file). Code anywhere else asks this module for a path or a name and never spells one, so
that renaming a file, or finding every reader of one, is a change in one place; a test enforces it
(tests/test_workdir.py).

The dense folder is COLMAP's own workspace layout (undistorted images and their model, depth and
normal maps), which pycolmap's fusion and our CPU stereo read as COLMAP writes it:
`DenseWorkspace` names it, so the same names serve a workspace that is not inside a work folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class DenseWorkspace:
    """COLMAP's dense workspace: undistorted images and model, stereo maps, and our fused cloud."""

    root: Path

    IMAGES = "images"
    SPARSE = "sparse"
    STEREO = "stereo"
    DEPTH_MAPS = "depth_maps"
    NORMAL_MAPS = "normal_maps"
    FUSED = "fused.ply"
    FRAME = "frame.json"  # in sparse/ and stereo/: the georeferenced frame the part is in (a new one moves it)
    STEREO_KEY = ".stereo_key"  # in stereo/: the stereo run its maps are of
    FUSION_CONFIG = "fusion.cfg"  # in stereo/: the views pycolmap's fusion reads (COLMAP's name)
    FUSION_TILES = "tiles"  # fusion's finished tiles while it works in parts, for a resume
    FUSION_TILE = ".fusion_tile"  # one tile's workspace while pycolmap fuses it
    COLMAP_FUSED = ".fused_colmap.ply"  # pycolmap's raw output, read and removed at once
    IMPORTED_FUSED = ".fused.import.ply"  # import-reconstruction's cloud while it is converted

    @property
    def images(self) -> Path:
        return self.root / self.IMAGES

    @property
    def sparse(self) -> Path:
        return self.root / self.SPARSE

    @property
    def stereo(self) -> Path:
        return self.root / self.STEREO

    @property
    def depth_maps(self) -> Path:
        return self.stereo / self.DEPTH_MAPS

    @property
    def normal_maps(self) -> Path:
        return self.stereo / self.NORMAL_MAPS

    @property
    def fused(self) -> Path:
        return self.root / self.FUSED


@dataclass(frozen=True)
class WorkDir:
    """One work folder. `WorkDir(path).risk` is its risk.ply; the names are class attributes for code
    that needs a name rather than a path (a glob, a message)."""

    root: Path

    # reconstruct (or import-reconstruction)
    RECONSTRUCTION = "reconstruction.json"
    DATABASE = "database.db"
    SFM = "sfm"  # the mapper's model, in its own frame (sparse/ holds it georeferenced)
    SPARSE = "sparse"
    DENSE = "dense"
    GEO_ORIGIN = "geo_origin.json"  # beside an imported model: its geographic origin
    STEP_RECORDS = ".stages"  # reconstruct's record of each finished inner step, for a resume
    # segment
    MASKS = "masks"
    SEGMENT_RECORD = "segment.json"  # inside masks/
    # project, measure, risk
    LABELLED = "labelled.ply"
    MEASURED = "measured.ply"
    DEBRIS_TABLE = "debris.csv"
    RISK = "risk.ply"
    HEATMAP_KE = "heatmap_ke.png"
    HEATMAP_CATEGORY = "heatmap_cat{category}.png"
    HEATMAP_PATTERNS = ("heatmap_cat*.png", "heatmap_ke.png")
    HEATMAP_GEOTIFF = "heatmaps.tif"  # the heatmaps' energies as GeoTIFF bands, in the output CRS
    # render, export, report
    RENDERS = "renders"
    RENDERS_RECORD = "renders.json"  # inside renders/
    SITE_CLOUD = "site.laz"
    OBJECTS_GEOJSON = "objects.geojson"
    REPORT = "report.html"
    # run and evaluate
    RUN_RECORD = "run.json"
    RUN_LOCK = ".run.lock"
    EVALUATION = "evaluation.json"

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def reconstruction(self) -> Path:
        return self.root / self.RECONSTRUCTION

    @property
    def database(self) -> Path:
        return self.root / self.DATABASE

    @property
    def sfm(self) -> Path:
        return self.root / self.SFM

    @property
    def sparse(self) -> Path:
        return self.root / self.SPARSE

    @property
    def step_records(self) -> Path:
        return self.root / self.STEP_RECORDS

    @property
    def dense(self) -> DenseWorkspace:
        return DenseWorkspace(self.root / self.DENSE)

    @property
    def fused(self) -> Path:
        return self.dense.fused

    @property
    def geo_origin(self) -> Path:
        return self.sparse / self.GEO_ORIGIN

    @property
    def masks(self) -> Path:
        return self.root / self.MASKS

    @property
    def segment_record(self) -> Path:
        return self.masks / self.SEGMENT_RECORD

    @property
    def labelled(self) -> Path:
        return self.root / self.LABELLED

    @property
    def measured(self) -> Path:
        return self.root / self.MEASURED

    @property
    def debris_table(self) -> Path:
        return self.root / self.DEBRIS_TABLE

    @property
    def risk(self) -> Path:
        return self.root / self.RISK

    @property
    def heatmap_ke(self) -> Path:
        return self.root / self.HEATMAP_KE

    def heatmap(self, category: int) -> Path:
        return self.root / self.HEATMAP_CATEGORY.format(category=category)

    @property
    def heatmap_geotiff(self) -> Path:
        return self.root / self.HEATMAP_GEOTIFF

    def heatmaps(self) -> list[Path]:
        """The heatmaps there are now, of every category and the maximum over them."""
        return sorted(p for pattern in self.HEATMAP_PATTERNS for p in self.root.glob(pattern))

    def risk_maps(self) -> list[Path]:
        """What risk draws from its table that is there now: the heatmap PNGs and the GeoTIFF. Removed
        together when the table they show goes stale; a rerun's outputs to compare."""
        return self.heatmaps() + [p for p in (self.heatmap_geotiff,) if p.is_file()]

    @property
    def renders(self) -> Path:
        return self.root / self.RENDERS

    @property
    def renders_record(self) -> Path:
        return self.renders / self.RENDERS_RECORD

    @property
    def site_cloud(self) -> Path:
        return self.root / self.SITE_CLOUD

    @property
    def objects_geojson(self) -> Path:
        return self.root / self.OBJECTS_GEOJSON

    @property
    def report(self) -> Path:
        return self.root / self.REPORT

    @property
    def run_record(self) -> Path:
        return self.root / self.RUN_RECORD

    @property
    def run_lock(self) -> Path:
        return self.root / self.RUN_LOCK

    @property
    def evaluation(self) -> Path:
        return self.root / self.EVALUATION


def contract_names() -> dict[str, str]:
    """Every name above, by attribute: what tests/test_workdir.py looks for elsewhere in the code."""
    names = {}
    for cls in (WorkDir, DenseWorkspace):
        for attr, value in vars(cls).items():
            if attr.isupper() and isinstance(value, str):
                names[f"{cls.__name__}.{attr}"] = value
    return names
