"""Shared synthetic jobsites for the measure and risk tests: clouds with exactly known volumes."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site

FT = 0.3048


def brighton_beach() -> Path | None:
    """The shared Brighton Beach survey: beside the repo, or in /work/shared for a clone elsewhere (CI)."""
    here = Path(__file__).resolve().parents[1]
    for base in (here.parent / "shared", Path("/work/shared")):
        d = base / "data" / "brighton_beach"
        if (d / "images").is_dir():
            return d
    return None


def site_module(name: str):  # noqa: ANN201 (a module of the extension's package)
    """A module of the synthetic sites under the package name scripts/make_site.py loads the extension
    with: addon.site.<name> (Blender glue) or addon.io.site.<name> (Blender-free)."""
    import importlib
    import importlib.util
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    try:
        import make_site
    finally:
        sys.path.pop(0)
    make_site.load_extension()
    glue, free = (f"{make_site.PACKAGE}.addon.{where}.{name}" for where in ("site", "io.site"))
    return importlib.import_module(glue if importlib.util.find_spec(glue) else free)


def standard_objects(seed: int = 1) -> list[SiteObject]:
    """Plywood stacks, a portable toilet, PVC and steel pipes and a W12x26 girder, at random yaws."""
    rng = np.random.default_rng(seed)

    def yaw() -> float:
        return float(rng.uniform(0, 180))

    return [
        SiteObject("box", 4, -3.5, 2.5, 8 * FT, 4 * FT, 20 * 0.018, yaw_deg=yaw()),
        SiteObject("box", 2, 3.5, 3.0, 1.22, 1.12, 2.29, yaw_deg=yaw()),
        SiteObject("box", 4, -3.5, -2.5, 8 * FT, 4 * FT, 40 * 0.018, yaw_deg=yaw()),
        SiteObject("pipe", 3, 3.5, -0.5, 3.0, 0.1143, 0.1143, yaw_deg=yaw()),
        SiteObject("pipe", 5, 3.5, -3.5, 3.0, 0.1143, 0.1143, yaw_deg=yaw()),
        SiteObject("ibeam", 1, 0.0, 0.0, 3.0, 0.165, 0.31, yaw_deg=yaw(), flange_thickness=0.011,
                   web_thickness=0.0066),
    ]  # fmt: skip


@functools.lru_cache(maxsize=8)
def standard_site(slope_deg: float = 0.0, azimuth_deg: float = 30.0, seed: int = 1):
    """(site, cloud): 12 x 11 m, 2 cm spacing, 1 cm noise, nadir and four oblique passes."""
    site = SyntheticSite((-6.0, 6.0, -5.5, 5.5), [GroundPlane(slope_deg, azimuth_deg)], standard_objects(seed))
    assert site.overlapping_pairs() == []
    return site, sample_site(site, spacing=0.02, noise=0.01, seed=seed)


def truth_of(site: SyntheticSite, cloud, instance: np.ndarray, object_id: int) -> SiteObject:
    """The true object most of a measured object's points come from."""
    true_instance = cloud.points["true_instance"][instance == object_id]
    return site.objects[int(np.bincount(true_instance + 1).argmax()) - 1]


def tolerance(obj: SiteObject) -> float:
    """The accuracy the measure stage promises: 3 % for 0.5 m3 and more, 10 % for pipes and girders."""
    if obj.kind in ("pipe", "ibeam"):
        return 0.10
    return 0.03 if obj.envelope_volume >= 0.5 else 0.10
