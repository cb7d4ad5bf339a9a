"""Scene specs of synthetic jobsites (TOML), checked key by key.

A spec says what the site holds (ground, debris per class with size ranges, background clutter),
how the drone flies over it and how it is rendered; the seed makes the rest (positions, yaws, sizes
within the ranges, sun, lighting) so the same spec and seed always give the same site. Every key is
known: a misspelt or out-of-range key stops with one line that names the file and the key, e.g.

    scenes/demo.toml: key 'flight.overlap' must be a number in [0, 0.95], got 1.2

Ranges are written [low, high] (or one number for a fixed value). See scenes/demo.toml for every
section with comments.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import InputError
from ..synth.site_extras import CameraEffects, HardNegatives, camera_effects, hard_negatives

# AISC W-shapes: depth d, flange width bf, flange thickness tf, web thickness tw (metres).
W_SHAPES: dict[str, tuple[float, float, float, float]] = {
    "W8x31": (0.2032, 0.2032, 0.0110, 0.0072),
    "W10x33": (0.2474, 0.2019, 0.0110, 0.0074),
    "W12x26": (0.3099, 0.1648, 0.0097, 0.0058),
    "W14x30": (0.3518, 0.1709, 0.0098, 0.0069),
    "W16x40": (0.4067, 0.1778, 0.0128, 0.0078),
    "W18x50": (0.4572, 0.1905, 0.0145, 0.0090),
}
# Schedule 40 pipe: nominal size (inches) -> outside diameter, wall thickness (metres).
SCHEDULE_40: dict[float, tuple[float, float]] = {
    1.5: (0.0483, 0.00368),
    2.0: (0.0603, 0.00391),
    3.0: (0.0889, 0.00549),
    4.0: (0.1143, 0.00602),
    6.0: (0.1683, 0.00711),
    8.0: (0.2191, 0.00818),
}
DEBRIS_SECTIONS = ("plywood", "metal_girder", "pvc_pipe", "metal_pipe", "portable_toilet")


@dataclass(frozen=True)
class Origin:
    lat: float
    lon: float
    alt: float


@dataclass(frozen=True)
class Ground:
    slope_deg: float = 0.0
    azimuth_deg: float = 0.0
    relief_m: float = 0.1
    relief_wavelength_m: float = 15.0
    mesh_spacing_m: float = 0.25
    gravel: float = 0.3
    grass: float = 0.2
    texture: str = "procedural"  # or "photo": gravel and grass from tiles of a real survey (docs/synthetic_sites.md)


@dataclass(frozen=True)
class Plywood:
    count: int = 0
    sheets: tuple[int, int] = (1, 40)
    thickness_mm: tuple[float, float] = (11.9, 19.0)
    sheet_m: tuple[float, float] = (2.4384, 1.2192)


@dataclass(frozen=True)
class Girders:
    count: int = 0
    sections: tuple[str, ...] = ("W12x26",)
    length_m: tuple[float, float] = (3.0, 9.0)


@dataclass(frozen=True)
class Pipes:
    singles: int = 0
    bundles: int = 0
    bundle_size: tuple[int, int] = (3, 10)
    nominal_in: tuple[float, ...] = (4.0,)
    length_m: tuple[float, float] = (3.0, 6.1)


@dataclass(frozen=True)
class Toilets:
    count: int = 0


@dataclass(frozen=True)
class Clutter:
    building_frames: int = 0
    containers: int = 0
    vehicles: int = 0
    fences: int = 0
    soil_piles: int = 0


@dataclass(frozen=True)
class Oblique:
    passes: int = 0
    tilt_deg: float = 30.0
    overlap: float = 0.7
    sidelap: float = 0.5


@dataclass(frozen=True)
class Flight:
    altitude_m: float = 30.0
    overlap: float = 0.8
    sidelap: float = 0.7
    heading_deg: float = 0.0
    images: int = 0  # 0: as many as overlap and sidelap give
    gps_noise_m: float = 0.0  # GPS error's standard deviation east and north
    gps_vertical_noise_m: float | None = None  # up; None: 1.5 x gps_noise_m (a GPS's height is worse)
    gps_altitude_drift_m: float = 0.0  # added to the GPS altitude linearly over the flight, first photo 0
    attitude_jitter_deg: float = 1.0
    position_jitter_m: float = 0.2
    margin_m: float = 0.0
    oblique: Oblique = Oblique()


@dataclass(frozen=True)
class CameraSpec:
    sensor_width_mm: float = 13.2
    focal_mm: float = 8.8
    resolution: tuple[int, int] = (1600, 1200)
    make: str = "debris-twin"
    model: str = "synthetic"


@dataclass(frozen=True)
class RenderSpec:
    samples: int = 2
    max_bounces: int = 1
    denoise: bool = False
    jpeg_quality: int = 90
    device: str = "CPU"
    sun_elevation_deg: tuple[float, float] = (35.0, 70.0)
    sun_azimuth_deg: tuple[float, float] = (0.0, 360.0)
    cloud_stride: int = 8


@dataclass(frozen=True)
class Output:
    depth: bool = True
    instances: bool = True
    blend: bool = True


@dataclass(frozen=True)
class SiteSpec:
    name: str
    seed: int
    size_m: tuple[float, float]
    origin: Origin
    ground: Ground
    plywood: Plywood
    metal_girder: Girders
    pvc_pipe: Pipes
    metal_pipe: Pipes
    portable_toilet: Toilets
    clutter: Clutter
    flight: Flight
    camera: CameraSpec
    render: RenderSpec
    output: Output
    source: str = "<spec>"
    hard_negatives: HardNegatives = HardNegatives()
    camera_effects: CameraEffects = CameraEffects()

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """xmin, xmax, ymin, ymax of the site in local metres (centred on the origin)."""
        w, h = self.size_m
        return (-w / 2, w / 2, -h / 2, h / 2)

    def digest(self) -> str:
        """A hash of everything that shapes the output, so a resumed run can tell its spec changed."""
        data = asdict(self)
        data.pop("source")
        # The GPS noise model's newer keys count only when set, so that sites made before them keep their digest.
        if data["flight"]["gps_vertical_noise_m"] is None:
            del data["flight"]["gps_vertical_noise_m"]
        if data["flight"]["gps_altitude_drift_m"] == 0.0:
            del data["flight"]["gps_altitude_drift_m"]
        # So do the hard negatives: a spec without them keeps its digest.
        if self.hard_negatives == HardNegatives():
            del data["hard_negatives"]
        if self.camera_effects == CameraEffects():
            del data["camera_effects"]
        if data["ground"]["texture"] == "procedural":
            del data["ground"]["texture"]
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _Reader:
    """Typed access to one TOML table that remembers which keys were read, to reject unknown ones."""

    def __init__(self, table: object, where: str, source: str) -> None:
        if not isinstance(table, dict):
            raise InputError(f"{source}: key '{where}' must be a table, got {table!r}")
        self.table, self.where, self.source, self.seen = table, where, source, set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, name: str, message: str) -> InputError:
        return InputError(f"{self.source}: key '{self.key(name)}' {message}")

    def get(self, name: str) -> object:
        self.seen.add(name)
        return self.table.get(name)

    def has(self, name: str) -> bool:
        return name in self.table

    def number(self, name: str, default: float, lo: float, hi: float, *, lo_open: bool = False) -> float:
        if not self.has(name):
            self.seen.add(name)
            return float(default)
        value = self.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(name, f"must be a number, got {value!r}")
        if value < lo or value > hi or (lo_open and value == lo):
            bracket = "(" if lo_open else "["
            raise self.fail(name, f"must be a number in {bracket}{lo:g}, {hi:g}], got {value!r}")
        return float(value)

    def integer(self, name: str, default: int, lo: int, hi: int) -> int:
        if not self.has(name):
            self.seen.add(name)
            return default
        value = self.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, f"must be an integer, got {value!r}")
        if value < lo or value > hi:
            raise self.fail(name, f"must be an integer in [{lo}, {hi}], got {value!r}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        if not self.has(name):
            self.seen.add(name)
            return default
        value = self.get(name)
        if not isinstance(value, bool):
            raise self.fail(name, f"must be true or false, got {value!r}")
        return value

    def string(self, name: str, default: str, choices: tuple[str, ...] | None = None) -> str:
        if not self.has(name):
            self.seen.add(name)
            return default
        value = self.get(name)
        if not isinstance(value, str) or not value:
            raise self.fail(name, f"must be a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def span(self, name: str, default: tuple, lo: float, hi: float, *, integer: bool = False) -> tuple:
        """A [low, high] range (or one value for both) inside [lo, hi]."""
        if not self.has(name):
            self.seen.add(name)
            return default
        value = self.get(name)
        if not isinstance(value, list):
            value = [value, value]
        kind = "integers" if integer else "numbers"
        ok = len(value) == 2 and all(
            not isinstance(v, bool) and isinstance(v, int if integer else (int, float)) and math.isfinite(v)
            for v in value
        )
        if not ok:
            raise self.fail(name, f"must be [low, high] {kind} (or one value), got {value!r}")
        if not (lo <= value[0] <= value[1] <= hi):
            raise self.fail(name, f"must be [low, high] with {lo:g} <= low <= high <= {hi:g}, got {value!r}")
        return (int(value[0]), int(value[1])) if integer else (float(value[0]), float(value[1]))

    def pair(self, name: str, default: tuple, lo: float, hi: float, *, integer: bool = False) -> tuple:
        """Two values (width, height), each in [lo, hi]."""
        if not self.has(name):
            self.seen.add(name)
            return default
        value = self.get(name)
        kind = int if integer else (int, float)
        if not (isinstance(value, list) and len(value) == 2
                and all(isinstance(v, kind) and not isinstance(v, bool) for v in value)):  # fmt: skip
            raise self.fail(name, f"must be two {'integers' if integer else 'numbers'}, got {value!r}")
        if not all(lo <= v <= hi for v in value):
            raise self.fail(name, f"values must be in [{lo:g}, {hi:g}], got {value!r}")
        return (int(value[0]), int(value[1])) if integer else (float(value[0]), float(value[1]))

    def sub(self, name: str) -> _Reader:
        self.seen.add(name)
        return _Reader(self.table.get(name, {}), self.key(name), self.source)

    def done(self) -> None:
        unknown = sorted(set(self.table) - self.seen)
        if unknown:
            raise self.fail(unknown[0], "is not a known key (misspelt?)")


def _pipes(r: _Reader) -> Pipes:
    nominal = r.get("nominal_in") if r.has("nominal_in") else [4.0]
    if not isinstance(nominal, list):
        nominal = [nominal]
    sizes = []
    for value in nominal:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) not in SCHEDULE_40:
            known = ", ".join(f"{k:g}" for k in SCHEDULE_40)
            raise r.fail("nominal_in", f"must list nominal pipe sizes in inches from {known}, got {value!r}")
        sizes.append(float(value))
    if not sizes:
        raise r.fail("nominal_in", "must list at least one size")
    pipes = Pipes(
        singles=r.integer("singles", 0, 0, 200),
        bundles=r.integer("bundles", 0, 0, 100),
        bundle_size=r.span("bundle_size", (3, 10), 2, 40, integer=True),
        nominal_in=tuple(sizes),
        length_m=r.span("length_m", (3.0, 6.1), 0.3, 12.0),
    )
    r.done()
    return pipes


def parse_spec(data: dict, source: str = "<spec>") -> SiteSpec:
    """Check a parsed TOML document and build the spec; InputError names the first bad key."""
    top = _Reader(data, "", source)
    name = top.string("name", Path(source).stem if source != "<spec>" else "site")
    seed = top.integer("seed", 0, 0, 2**31 - 1)
    size, origin = _site(top)
    ground = _ground(top)
    plywood, girders, pvc, steel, toilets = _debris(top)
    clutter = _clutter(top)
    flight = _flight(top)
    camera = _camera(top)
    render = _render(top)
    out = top.sub("output")
    output = Output(out.boolean("depth", True), out.boolean("instances", True), out.boolean("blend", True))
    out.done()
    negatives = hard_negatives(top.sub("hard_negatives"))
    effects = camera_effects(top.sub("camera_effects"))
    top.done()

    spec = SiteSpec(name, seed, size, origin, ground, plywood, girders, pvc, steel, toilets, clutter, flight,
                    camera, render, output, source, negatives, effects)  # fmt: skip
    _check_view(spec)
    return spec


def _site(top: _Reader) -> tuple[tuple[float, float], Origin]:
    """[site]: its size and geographic origin."""
    site = top.sub("site")
    size = site.pair("size_m", (30.0, 24.0), 2.0, 2000.0)
    if not site.has("origin"):
        raise site.fail("origin", "is missing (the geographic origin: lat, lon, alt)")
    o = site.sub("origin")
    for part in ("lat", "lon", "alt"):
        if not o.has(part):
            raise o.fail(part, "is missing")
    origin = Origin(o.number("lat", 0, -89.0, 89.0), o.number("lon", 0, -180.0, 180.0),
                    o.number("alt", 0, -500.0, 9000.0))  # fmt: skip
    o.done()
    site.done()
    return size, origin


def _ground(top: _Reader) -> Ground:
    """[ground]."""
    g = top.sub("ground")
    ground = Ground(
        slope_deg=g.number("slope_deg", 0.0, 0.0, 15.0),
        azimuth_deg=g.number("azimuth_deg", 0.0, -360.0, 360.0),
        relief_m=g.number("relief_m", 0.1, 0.0, 3.0),
        relief_wavelength_m=g.number("relief_wavelength_m", 15.0, 2.0, 500.0),
        mesh_spacing_m=g.number("mesh_spacing_m", 0.25, 0.05, 2.0),
        gravel=g.number("gravel", 0.3, 0.0, 1.0),
        grass=g.number("grass", 0.2, 0.0, 1.0),
        texture=g.string("texture", "procedural", ("procedural", "photo")),
    )
    g.done()
    return ground


def _debris(top: _Reader) -> tuple[Plywood, Girders, Pipes, Pipes, Toilets]:
    """[debris.*]: the debris of each class."""
    debris = top.sub("debris")
    p = debris.sub("plywood")
    plywood = Plywood(
        count=p.integer("count", 0, 0, 200),
        sheets=p.span("sheets", (1, 40), 1, 60, integer=True),
        thickness_mm=p.span("thickness_mm", (11.9, 19.0), 3.0, 40.0),
        sheet_m=p.pair("sheet_m", (2.4384, 1.2192), 0.3, 4.0),
    )
    p.done()
    gi = debris.sub("metal_girder")
    sections = gi.get("sections") if gi.has("sections") else ["W12x26"]
    if not isinstance(sections, list) or not sections or any(s not in W_SHAPES for s in sections):
        raise gi.fail("sections", f"must list W-shapes from {', '.join(W_SHAPES)}, got {sections!r}")
    girders = Girders(
        count=gi.integer("count", 0, 0, 200),
        sections=tuple(sections),
        length_m=gi.span("length_m", (3.0, 9.0), 0.5, 20.0),
    )
    gi.done()
    pvc = _pipes(debris.sub("pvc_pipe"))
    steel = _pipes(debris.sub("metal_pipe"))
    t = debris.sub("portable_toilet")
    toilets = Toilets(count=t.integer("count", 0, 0, 100))
    t.done()
    debris.done()
    return plywood, girders, pvc, steel, toilets


def _clutter(top: _Reader) -> Clutter:
    """[clutter]: background objects."""
    c = top.sub("clutter")
    clutter = Clutter(
        building_frames=c.integer("building_frames", 0, 0, 4),
        containers=c.integer("containers", 0, 0, 30),
        vehicles=c.integer("vehicles", 0, 0, 30),
        fences=c.integer("fences", 0, 0, 4),
        soil_piles=c.integer("soil_piles", 0, 0, 30),
    )
    c.done()
    return clutter


def _flight(top: _Reader) -> Flight:
    """[flight] and [flight.oblique]."""
    f = top.sub("flight")
    ob = f.sub("oblique")
    oblique = Oblique(
        passes=ob.integer("passes", 0, 0, 4),
        tilt_deg=ob.number("tilt_deg", 30.0, 5.0, 45.0),
        overlap=ob.number("overlap", 0.7, 0.0, 0.95),
        sidelap=ob.number("sidelap", 0.5, 0.0, 0.95),
    )
    ob.done()
    flight = Flight(
        altitude_m=f.number("altitude_m", 30.0, 3.0, 300.0),
        overlap=f.number("overlap", 0.8, 0.0, 0.95),
        sidelap=f.number("sidelap", 0.7, 0.0, 0.95),
        heading_deg=f.number("heading_deg", 0.0, -360.0, 360.0),
        images=f.integer("images", 0, 0, 5000),
        gps_noise_m=f.number("gps_noise_m", 0.0, 0.0, 50.0),
        gps_vertical_noise_m=f.number("gps_vertical_noise_m", 0.0, 0.0, 100.0) if f.has("gps_vertical_noise_m")
        else None,
        gps_altitude_drift_m=f.number("gps_altitude_drift_m", 0.0, -1000.0, 1000.0),
        attitude_jitter_deg=f.number("attitude_jitter_deg", 1.0, 0.0, 10.0),
        position_jitter_m=f.number("position_jitter_m", 0.2, 0.0, 10.0),
        margin_m=f.number("margin_m", 0.0, 0.0, 500.0),
        oblique=oblique,
    )
    f.done()
    return flight


def _camera(top: _Reader) -> CameraSpec:
    """[camera]."""
    cam = top.sub("camera")
    camera = CameraSpec(
        sensor_width_mm=cam.number("sensor_width_mm", 13.2, 1.0, 100.0),
        focal_mm=cam.number("focal_mm", 8.8, 1.0, 500.0),
        resolution=cam.pair("resolution", (1600, 1200), 16, 16384, integer=True),
        make=cam.string("make", "debris-twin"),
        model=cam.string("model", "synthetic"),
    )
    cam.done()
    return camera


def _render(top: _Reader) -> RenderSpec:
    """[render]."""
    rd = top.sub("render")
    render = RenderSpec(
        samples=rd.integer("samples", 2, 1, 4096),
        max_bounces=rd.integer("max_bounces", 1, 0, 32),
        denoise=rd.boolean("denoise", False),
        jpeg_quality=rd.integer("jpeg_quality", 90, 1, 100),
        device=rd.string("device", "CPU", ("CPU", "GPU")),
        sun_elevation_deg=rd.span("sun_elevation_deg", (35.0, 70.0), 5.0, 90.0),
        sun_azimuth_deg=rd.span("sun_azimuth_deg", (0.0, 360.0), -360.0, 720.0),
        cloud_stride=rd.integer("cloud_stride", 8, 1, 1024),
    )
    rd.done()
    return render


def _check_view(spec: SiteSpec) -> None:
    """Views must see only ground, never the horizon, or the truth would have sky in it."""
    w, h = spec.camera.resolution
    half_diag = math.degrees(math.atan(math.hypot(1.0, h / w) * spec.camera.sensor_width_mm / 2 / spec.camera.focal_mm))
    if spec.flight.oblique.passes and spec.flight.oblique.tilt_deg + half_diag > 75.0:
        raise InputError(
            f"{spec.source}: key 'flight.oblique.tilt_deg' {spec.flight.oblique.tilt_deg:g} plus the camera's half "
            f"diagonal field of view {half_diag:.1f} deg exceeds 75 deg (views would reach the horizon)"
        )


def load_spec(path: str | os.PathLike[str]) -> SiteSpec:
    """Read and check a spec file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    return parse_spec(data, str(path))


def site_render_complete(sitedir: str | os.PathLike[str]) -> bool | None:
    """Whether make_site finished rendering the site (its truth/site.json says so at the end; objects.json
    is written first, so an interrupted render has that too). None without such a record: a site made
    by hand, or by an older renderer."""
    path = Path(sitedir) / "truth" / "site.json"
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError:
        raise InputError(f"{path}: not valid JSON") from None
    if not isinstance(record, dict) or "shots" not in record:
        return None
    return record.get("complete") is True


def rendered_site_identity(sitedir: str | os.PathLike[str]) -> dict:
    """{"name", "seed"} of a rendered site, as model metadata records the sites it used (not this
    machine's paths): from truth/site.json, else truth/objects.json (which older renders carry
    alone), else the folder's name and no seed."""
    sitedir = Path(sitedir)
    for record in ("site.json", "objects.json"):
        path = sitedir / "truth" / record
        if path.is_file():
            try:
                data = json.loads(path.read_text())
            except ValueError:
                raise InputError(f"{path}: not valid JSON") from None
            return {"name": data.get("name", sitedir.name), "seed": data.get("seed")}
    return {"name": sitedir.name, "seed": None}
