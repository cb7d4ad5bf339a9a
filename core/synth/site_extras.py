"""The newer tables of a site spec: [hard_negatives] and [camera_effects] (core/site_spec.py reads them).

Both default to nothing at all, and a spec without them has the digest it had before they existed
(SiteSpec.digest leaves them out while they are at their defaults). docs/synthetic_sites.md lists the keys.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

Reader = Any  # core.site_spec._Reader: typed access to one TOML table that refuses unknown keys


@dataclass(frozen=True)
class Culverts:
    count: int = 0  # single pipes
    stacks: int = 0  # rows and pyramids of pipes
    stack_size: tuple[int, int] = (3, 6)
    diameter_m: tuple[float, float] = (0.3, 1.5)
    length_m: tuple[float, float] = (1.2, 2.4)


@dataclass(frozen=True)
class PrecastBoxes:
    count: int = 0
    side_m: tuple[float, float] = (1.0, 2.0)
    height_m: tuple[float, float] = (1.0, 1.8)
    open_top: float = 0.3  # share of boxes without a top
    lid: float = 0.3  # share of boxes with a loose lid on top


@dataclass(frozen=True)
class Manholes:
    count: int = 0
    diameter_m: tuple[float, float] = (1.0, 1.5)
    height_m: tuple[float, float] = (0.2, 0.9)
    cover: float = 0.5  # share of rings with a cast-iron cover


@dataclass(frozen=True)
class Rocks:
    count: int = 0
    size_m: tuple[float, float] = (0.2, 1.0)


@dataclass(frozen=True)
class RubblePiles:
    count: int = 0
    radius_m: tuple[float, float] = (0.8, 2.0)
    height_m: tuple[float, float] = (0.3, 0.9)


@dataclass(frozen=True)
class Roads:
    count: int = 0
    width_m: tuple[float, float] = (3.0, 6.0)
    length_m: tuple[float, float] = (10.0, 20.0)
    surface: str = "mixed"  # asphalt, dirt or mixed (alternating, asphalt first)
    edge: str = "mixed"  # curb (raised kerbs), drop (a raised road: the shoulder drops off) or mixed (alternating)
    edge_height_m: tuple[float, float] = (0.08, 0.2)


@dataclass(frozen=True)
class TyreTracks:
    count: int = 0
    length_m: tuple[float, float] = (5.0, 12.0)
    gauge_m: tuple[float, float] = (1.6, 2.0)
    rut_width_m: tuple[float, float] = (0.25, 0.4)


@dataclass(frozen=True)
class Puddles:
    count: int = 0
    radius_m: tuple[float, float] = (0.4, 1.5)


@dataclass(frozen=True)
class TreeShadows:
    count: int = 0
    canopy_m: tuple[float, float] = (3.0, 7.0)  # canopy diameter
    height_m: tuple[float, float] = (5.0, 10.0)  # canopy centre above the ground


@dataclass(frozen=True)
class Litter:
    count: int = 0  # patches of scattered pieces
    pieces: tuple[int, int] = (5, 20)
    size_m: tuple[float, float] = (0.05, 0.4)
    spread_m: tuple[float, float] = (1.0, 3.0)  # patch radius


@dataclass(frozen=True)
class HardNegatives:
    """Things on a site that are not debris (class 0) but look like it from the air."""

    culvert: Culverts = Culverts()
    precast_box: PrecastBoxes = PrecastBoxes()
    manhole: Manholes = Manholes()
    rock: Rocks = Rocks()
    rubble_pile: RubblePiles = RubblePiles()
    road: Roads = Roads()
    tyre_track: TyreTracks = TyreTracks()
    puddle: Puddles = Puddles()
    tree_shadow: TreeShadows = TreeShadows()
    litter: Litter = Litter()


@dataclass(frozen=True)
class CameraEffects:
    """A consumer drone camera's flaws, applied to each photo after the render; all off by default."""

    vignetting: float = 0.0  # light lost in the corners (0 none, 1 black corners), cos^4-like falloff
    noise: float = 0.0  # sensor noise: standard deviation in 8-bit levels at mid-grey (shot noise, plus read noise)
    motion_blur_px: float = 0.0  # blur length along the drone's direction of travel, in pixels
    haze: float = 0.0  # a veil of bright air over the whole photo (0 clear, 1 white-out)
    overcast: float = 0.0  # flat light: 1 is a sky without a visible sun (soft, weak shadows)

    @property
    def post(self) -> bool:
        """Whether any effect touches the photo after the render (overcast changes the light instead)."""
        return bool(self.vignetting or self.noise or self.motion_blur_px or self.haze)


def hard_negatives(r: Reader) -> HardNegatives:
    """The [hard_negatives] table: one sub-table per kind, each a count and size ranges."""

    def kind(name: str, build: type, read: object) -> object:
        sub = r.sub(name)
        value = build(**read(sub))
        sub.done()
        return value

    mixed = ("asphalt", "dirt", "mixed")
    out = HardNegatives(
        culvert=kind("culvert", Culverts, lambda t: {
            "count": t.integer("count", 0, 0, 200), "stacks": t.integer("stacks", 0, 0, 50),
            "stack_size": t.span("stack_size", (3, 6), 2, 20, integer=True),
            "diameter_m": t.span("diameter_m", (0.3, 1.5), 0.2, 3.0),
            "length_m": t.span("length_m", (1.2, 2.4), 0.5, 4.0)}),
        precast_box=kind("precast_box", PrecastBoxes, lambda t: {
            "count": t.integer("count", 0, 0, 200), "side_m": t.span("side_m", (1.0, 2.0), 0.5, 4.0),
            "height_m": t.span("height_m", (1.0, 1.8), 0.3, 3.0), "open_top": t.number("open_top", 0.3, 0.0, 1.0),
            "lid": t.number("lid", 0.3, 0.0, 1.0)}),
        manhole=kind("manhole", Manholes, lambda t: {
            "count": t.integer("count", 0, 0, 200), "diameter_m": t.span("diameter_m", (1.0, 1.5), 0.6, 3.0),
            "height_m": t.span("height_m", (0.2, 0.9), 0.05, 3.0), "cover": t.number("cover", 0.5, 0.0, 1.0)}),
        rock=kind("rock", Rocks, lambda t: {
            "count": t.integer("count", 0, 0, 1000), "size_m": t.span("size_m", (0.2, 1.0), 0.05, 3.0)}),
        rubble_pile=kind("rubble_pile", RubblePiles, lambda t: {
            "count": t.integer("count", 0, 0, 100), "radius_m": t.span("radius_m", (0.8, 2.0), 0.3, 5.0),
            "height_m": t.span("height_m", (0.3, 0.9), 0.1, 3.0)}),
        road=kind("road", Roads, lambda t: {
            "count": t.integer("count", 0, 0, 10), "width_m": t.span("width_m", (3.0, 6.0), 1.0, 15.0),
            "length_m": t.span("length_m", (10.0, 20.0), 2.0, 500.0),
            "surface": t.string("surface", "mixed", mixed),
            "edge": t.string("edge", "mixed", ("curb", "drop", "mixed")),
            "edge_height_m": t.span("edge_height_m", (0.08, 0.2), 0.02, 0.5)}),
        tyre_track=kind("tyre_track", TyreTracks, lambda t: {
            "count": t.integer("count", 0, 0, 50), "length_m": t.span("length_m", (5.0, 12.0), 1.0, 200.0),
            "gauge_m": t.span("gauge_m", (1.6, 2.0), 1.0, 3.0),
            "rut_width_m": t.span("rut_width_m", (0.25, 0.4), 0.1, 1.0)}),
        puddle=kind("puddle", Puddles, lambda t: {
            "count": t.integer("count", 0, 0, 100), "radius_m": t.span("radius_m", (0.4, 1.5), 0.1, 5.0)}),
        tree_shadow=kind("tree_shadow", TreeShadows, lambda t: {
            "count": t.integer("count", 0, 0, 20), "canopy_m": t.span("canopy_m", (3.0, 7.0), 1.0, 20.0),
            "height_m": t.span("height_m", (5.0, 10.0), 2.0, 30.0)}),
        litter=kind("litter", Litter, lambda t: {
            "count": t.integer("count", 0, 0, 100), "pieces": t.span("pieces", (5, 20), 1, 200, integer=True),
            "size_m": t.span("size_m", (0.05, 0.4), 0.01, 1.5),
            "spread_m": t.span("spread_m", (1.0, 3.0), 0.2, 20.0)}),
    )
    r.done()
    return out


def camera_effects(fx: Reader) -> CameraEffects:
    """The [camera_effects] table."""
    effects = CameraEffects(
        vignetting=fx.number("vignetting", 0.0, 0.0, 1.0),
        noise=fx.number("noise", 0.0, 0.0, 50.0),
        motion_blur_px=fx.number("motion_blur_px", 0.0, 0.0, 30.0),
        haze=fx.number("haze", 0.0, 0.0, 1.0),
        overcast=fx.number("overcast", 0.0, 0.0, 1.0),
    )
    fx.done()
    return effects
