"""report.html: one self-contained page a safety director can act on and forward (images embedded).

It reads what the stages left in a work dir (debris.csv with risk columns, risk.ply's metadata,
heatmaps, renders, run.json) and writes a ranked action list, per-class totals, the heatmaps, the
method and its limits, and the run's provenance. Plots are matplotlib PNGs; the page prints to PDF
on A4 or Letter (print CSS: no backgrounds needed, page breaks before large sections).

Numbers are shown in SI or US customary units (io/units.py: every size, volume, mass, speed and energy on
the page, and the numbers with a unit in the stages' warnings); the files it reads stay SI. The head says
when the survey was flown (the photos' EXIF DateTimeOriginal: what reconstruct recorded, else read from
the photos it used, where they still are) and the coordinate system the twin is placed in (the cloud's
geographic origin), with latitude and longitude of every object for a projected one too.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.georef import LocalFrame, ground_sample
from ..io.atomic import atomic_write
from ..io.debris_table import is_unclassified, read_table, read_table_for
from ..io.plyio import GeoOrigin, read_ply
from ..io.tables import ClassTable, load_categories, load_classes
from ..io.units import Units
from ..pipeline.runwatch import renders_missing
from ..pipeline.workdir import WorkDir
from .measure_ground import may_extend_beyond_cloud
from .risk import urgency

STYLE = """
body { font-family: Helvetica, Arial, sans-serif; color: #222; margin: 2em auto; max-width: 60em; line-height: 1.4; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; } h2 { border-bottom: 2px solid #444; padding-bottom: 0.1em; }
.sub { color: #555; margin-top: 0; }
table { border-collapse: collapse; width: 100%; font-size: 0.9em; margin: 0.6em 0 1.2em; }
th, td { border-bottom: 1px solid #ccc; padding: 0.25em 0.5em; text-align: right; }
th { background: #eee; } td.l, th.l { text-align: left; }
.urgent { background: #fde0dc; } .high { background: #fff1d6; }
.box { border: 1px solid #bbb; padding: 0.6em 1em; margin: 1em 0; background: #fafafa; }
img { max-width: 100%; } figure { margin: 1em 0; page-break-inside: avoid; }
figcaption { color: #555; font-size: 0.85em; }
.grid { display: grid; grid-template-columns: 1fr 1fr; gap: 1em; }
thead { display: table-header-group; }
@media print { body { margin: 0; max-width: none; font-size: 10pt; }
  h2 { page-break-before: always; page-break-after: avoid; } h2.first, h2.flow { page-break-before: avoid; }
  tr { page-break-inside: avoid; } .grid { grid-template-columns: 1fr 1fr; }
  table.ranked { font-size: 7.5pt; } table.ranked td { padding: 0.2em 0.3em; }
  table.ranked td:not(.l) { white-space: nowrap; } }
"""


@dataclass
class _Row:
    raw: dict
    rank: int = 0

    def __getitem__(self, key: str) -> object:
        return self.raw[key]


def _embed_png(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _figure_png(fig: object) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")  # type: ignore[attr-defined]
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _lat_lons(geo: GeoOrigin | None, rows: list[dict]) -> list[str]:
    """WGS84 "lat, lon" of each row's (x, y, z): through the local frame of a geographic origin, or from the
    projected CRS's coordinates (geo/crs.py); "" for each where the cloud has no origin or PROJ cannot.
    A table that states them (its latitude and longitude columns) is taken at its word."""
    if rows and all(r.get("latitude") is not None and r.get("longitude") is not None for r in rows):
        return [f"{float(r['latitude']):.6f}, {float(r['longitude']):.6f}" for r in rows]
    if geo is None or not rows:
        return [""] * len(rows)
    xyz = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows], np.float64)
    try:
        if geo.offset is not None and geo.crs_text is not None:
            from ..geo import crs as C

            grid = geo.to_crs(xyz)
            lon, lat = C.to_lonlat(geo.pyproj_crs(), grid[:, 0], grid[:, 1])
        elif geo.lat is not None and geo.lon is not None:
            lat, lon, _ = LocalFrame.from_geo_origin(geo).geodetic_from_enu(xyz)
        else:
            return [""] * len(rows)
    except (InputError, ImportError):
        return [""] * len(rows)
    return [f"{a:.6f}, {o:.6f}" if np.isfinite(a) and np.isfinite(o) else "" for a, o in zip(lat, lon, strict=True)]


def _crs_text(geo: GeoOrigin | None) -> str:
    """The coordinate system the twin is placed in, as a surveyor names it: "NAD83(2011) / UTM zone 17N
    (EPSG:6346)", with its unit where not metres and how latitude and longitude come from it."""
    if geo is None:
        return "none: the twin is not placed on Earth (local coordinates only)"
    if geo.offset is None or geo.crs_text is None:
        if geo.lat is None or geo.lon is None:
            return "none: the twin is not placed on Earth (local coordinates only)"
        return (f"WGS 84 (EPSG:4326) latitude, longitude and ellipsoidal height; the twin's local east, north, "
                f"up frame is centred at {geo.lat:.6f}, {geo.lon:.6f}")  # fmt: skip
    try:
        from ..geo import crs as C

        crs = geo.pyproj_crs()
        s = C.summary(crs)
        op = C.operation(crs, C.WGS84_GEOGRAPHIC)
    except (InputError, ImportError):
        return html.escape(geo.crs_text)
    if s.epsg is not None:
        code = f"EPSG:{s.epsg}"
    elif s.horizontal_epsg is not None:
        code = f"EPSG:{s.horizontal_epsg}" + (f"+{s.vertical_epsg}" if s.vertical_epsg is not None else "")
    else:
        code = "no EPSG code"
    text = f"{html.escape(s.name)} ({code})"
    if s.unit != "metre" or s.vertical_unit != "metre":
        plural = {u: html.escape(u[:-4] + "feet" if u.endswith("foot") else u + "s") for u in (s.unit, s.vertical_unit)}
        text += (f", in {plural[s.unit]}" + (f" (heights in {plural[s.vertical_unit]})"
                                            if s.vertical_unit != s.unit else ""))  # fmt: skip
    if op.accuracy_m:
        text += (f"; latitudes and longitudes through {html.escape(op.description)}, good to about "
                 f"{op.accuracy_m:g} m")  # fmt: skip
    elif op.accuracy_m is None:
        text += f"; latitudes and longitudes through {html.escape(op.description)}, of unstated accuracy"
    return text


EXIF_IFD, DATETIME_ORIGINAL = 0x8769, 36867


def _photo_time(path: Path) -> datetime | None:
    """A photo's EXIF DateTimeOriginal, read from its header only; None where it has none."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            stamp = im.getexif().get_ifd(EXIF_IFD).get(DATETIME_ORIGINAL)
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        return None
    if isinstance(stamp, bytes):
        stamp = stamp.decode("ascii", errors="ignore")
    try:
        return datetime.strptime(str(stamp or "").replace("\x00", "").strip()[:19], "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None


def _capture_times(recon: dict) -> list[datetime]:
    """When the photos behind the twin were taken: the first and last capture time reconstruct recorded
    ("capture_times"), else the EXIF of the registered photos in the folder it read them from, where that
    folder is still there; [] when neither says."""
    recorded = recon.get("capture_times")
    if isinstance(recorded, dict):
        times = []
        for stamp in (recorded.get("first"), recorded.get("last")):
            try:
                times.append(datetime.strptime(str(stamp).strip()[:19], "%Y:%m:%d %H:%M:%S"))
            except ValueError:
                pass
        if times:
            return sorted(times)
    folder = Path(str(recon["images_dir"])) if recon.get("images_dir") else None
    if folder is None or not folder.is_dir():
        return []
    from ..io.images import list_image_files

    names = [str(n) for n in recon.get("registered") or list_image_files(folder)]
    return sorted(t for t in (_photo_time(folder / n) for n in names if (folder / n).is_file()) if t is not None)


def _survey_date(recon: dict) -> str:
    """The survey's date for the page's head: "2024-09-12 (photos taken 10:01 to 10:24, camera clock)", or
    the first and last dates where the flights spread over days; "unknown" where no capture time can be read."""
    times = _capture_times(recon)
    if not times:
        return "unknown"
    first, last = times[0], times[-1]
    if first.date() == last.date():
        span = f"{first:%H:%M}" + (f" to {last:%H:%M}" if f"{last:%H:%M}" != f"{first:%H:%M}" else "")
        return f"{first:%Y-%m-%d} (photos taken {span}, camera clock)"
    return f"{first:%Y-%m-%d} to {last:%Y-%m-%d}"


def _category_plot(rows: list[dict], classes: ClassTable, keys: list[str], units: Units) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    labels = [k.replace("ke_cat", "Cat ").replace("_J", "") for k in keys]
    bottom = np.zeros(len(keys))
    scale, scale_label = units.energy_scale()
    for debris in classes.debris:
        values = np.array([sum(float(r[k]) for r in rows if r["class"] == debris.name) for k in keys]) / scale
        if values.any():
            ax.bar(labels, values, bottom=bottom, color=debris.color, label=debris.label)
            bottom += values
    ax.set_ylabel(f"total kinetic energy ({scale_label.replace('-', '·')})")
    ax.set_title("Energy the site's debris could carry, by category")
    ax.legend(fontsize=8, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    uri = _figure_png(fig)
    plt.close(fig)
    return uri


def _labels_text(work: WorkDir, run_info: dict, classes: ClassTable) -> str:
    """What labelled the photos, and how well it does on held-out synthetic sites by its own account."""
    labels = str(run_info.get("labels", ""))
    if labels == "truth":
        return ("Labels: the synthetic site's true masks, not the network (a validation run: what the geometry "
                "alone achieves).")  # fmt: skip
    summary_path = work.segment_record
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    accuracy = summary.get("model_accuracy")
    known = summary.get("model_version") or labels.removeprefix("network ")
    name = f"the segmentation network {html.escape(str(known))}" if known else "a segmentation network"
    if not accuracy:
        return (f"Labels: {name}, whose accuracy this run cannot state (its model file gives none). Check the list "
                "against the site.")  # fmt: skip
    per_class = sorted(accuracy.get("iou", {}).items(), key=lambda kv: kv[1])
    weakest = [f"{html.escape(classes.by_name(n).label)} {v:.2f}" for n, v in per_class
               if n in {c.name for c in classes.debris}][:2]  # fmt: skip
    return (f"Labels: {name}. On held-out synthetic sites it scores a mean IoU of "
            f"{accuracy['miou_debris']:.2f} over the debris classes (1 is perfect), weakest on "
            f"{' and '.join(weakest)}: objects of those classes may be missed, split or invented. Fusing the labels "
            "of every view that sees a point makes the 3D labels better than this, but walk the site with the "
            "list before relying on it.")  # fmt: skip


def _outline_text(meta: dict, units: Units) -> str:
    sigma = meta.get("outline_sigma_m")
    if not sigma:
        return ""
    return (f" (&plusmn; {units.text('small', sigma)} all round: the stereo and the network's edges, as "
            "measured on held-out survey sites)")


def _georef_warnings(work: WorkDir) -> list[str]:
    """The reconstruction's word that its GPS georeference cannot be trusted, for the report's warnings."""
    from ..geo.georef_fit import untrusted_warning

    path = work.reconstruction
    reason = (json.loads(path.read_text()).get("georef") or {}).get("untrusted_reason") if path.is_file() else None
    return [untrusted_warning(str(reason))] if reason else []


def _reconstruction(work: WorkDir) -> dict:
    path = work.reconstruction
    return json.loads(path.read_text()) if path.is_file() else {}


def _survey_items(work: WorkDir, meta: dict, units: Units) -> list[str]:
    """How good the survey behind the twin is: photos used, ground sample, placement and scale, and the
    ground each network pixel covered against what its volume calibration assumed. Plain-language <li>s."""
    items = []
    recon = _reconstruction(work)
    georef = recon.get("georef") or {}
    m = lambda value, spec=".2f": units.text("length", value, spec)  # noqa: E731 (a distance, in the units)
    registered, rejected = recon.get("registered") or [], recon.get("rejected") or {}
    if registered:
        text = f"Photos: {len(registered)} of {len(registered) + len(rejected)} used."
        if rejected:
            listed = list(rejected.items())[:5]
            shown = "; ".join(f"{html.escape(str(n))} ({html.escape(str(why))})" for n, why in listed)
            text += f" Left out: {shown}{' ...' if len(rejected) > 5 else ''}."
        items.append(text)
    if isinstance(imported := recon.get("imported"), dict):
        # Only the names: the report is forwarded, and the folders are the sender's.
        def tail(path: object) -> str:
            return html.escape("/".join(Path(str(path)).parts[-2:]))

        made = f"the model {tail(imported.get('model'))}"
        if imported.get("cloud"):
            made += f" and the dense cloud {tail(imported['cloud'])}"
        items.append(f"Reconstruction: made by another tool and imported ({made}); its geometry, and so the "
                     "volumes' accuracy, are that tool's.")  # fmt: skip
    sample = ground_sample(georef)
    if sample:
        per_pixel, image_size = sample
        items.append(f"Ground sample: {units.text('small', per_pixel)} per photo pixel ({image_size} px photos).")
    source, rms = georef.get("source"), georef.get("rms_m")
    if source in ("exif", "geo.txt") and georef.get("horizontal_rms_m") is not None:
        vertical = georef.get("vertical_rms_m")
        items.append(f"Placed by the photos' GPS: level from the {html.escape(str(georef.get('level_from')))}, "
                     f"heading, scale and position from the horizontal GPS of {georef.get('cameras_used')} of "
                     f"{georef.get('images_with_gps')} photos ({georef.get('inliers')} within "
                     f"{m(recon.get('options', {}).get('gps_threshold', 5), 'g' if not units.us else '.1f')}), "
                     f"which agree with the reconstruction within {m(georef['horizontal_rms_m'])} RMS horizontally"
                     + (f" and {m(vertical)} vertically after the GPS altitude's drift of "
                        f"{m(georef.get('altitude_drift_m', 0), '+.1f')} over the flight" if vertical is not None
                        else "")
                     + ": positions are good to about that, not to survey grade.")  # fmt: skip
    elif source in ("exif", "geo.txt") and rms is not None:
        items.append(f"Placed by the drone's GPS ({georef.get('inliers', '?')} photos), which agrees with the "
                     f"reconstruction within {m(rms)} RMS: positions are good to about that, not to survey "
                     "grade.")  # fmt: skip
    elif source == "gcp" and rms is not None:
        items.append(f"Placed by {len(georef.get('points') or {})} ground control points, fitting within "
                     f"{m(rms, '.3f')} RMS.")  # fmt: skip
    elif isinstance(source, str) and source.startswith("EPSG:"):
        items.append(f"Placed in {html.escape(source)}, the projected coordinate system the imported model was in.")
    elif source == "cloud geo origin":
        items.append("Placed where the imported cloud's own geographic origin puts it.")
    elif source == "scale_from":
        items.append("Scaled from the one distance given (--scale-from): no geographic position; its accuracy is "
                     "that of the distance.")  # fmt: skip
    sigma = georef.get("scale_sigma")
    if sigma:
        # Older measurements left the scale out of each object's error; say which kind this one is.
        included = meta.get("scale_sigma") is not None
        items.append(f"Scale: &plusmn; {100 * sigma:.1f} % (one standard deviation, from the fit above), so every "
                     f"volume, mass and energy carries {'' if included else 'a further '}&plusmn; "
                     f"{300 * sigma:.1f} % that moves them all together"
                     f"{' (part of each object&rsquo;s &plusmn;)' if included else ''}; it does not change the order "
                     "of the list.")  # fmt: skip
    segment_path = work.segment_record
    segment = json.loads(segment_path.read_text()) if segment_path.is_file() else {}
    long_side, calibrated = segment.get("network_long_side"), segment.get("calibrated_network_pixel_m")
    if sample and long_side:
        network_pixel = per_pixel * image_size / long_side
        text = (f"The segmentation network saw the photos at {long_side} px, {units.text('small', network_pixel)} "
                "of ground per network pixel")
        if calibrated:
            ratio = network_pixel / calibrated
            if 0.8 <= ratio <= 1.25:
                text += f", close to the {units.text('small', calibrated)} its volume calibration was fitted at."
            else:
                text += (f". <b>Its volume calibration was fitted at {units.text('small', calibrated)}</b>: "
                         f"outlines of toilets and stacks may come out {'wider' if ratio < 1 else 'narrower'} than "
                         "they were there, and their volumes with them (the model card has the figures).")  # fmt: skip
        else:
            text += "."
        items.append(text)
    return items


UNCLASSIFIED_LISTED = 20  # the largest; all are in debris.csv and objects.geojson


def _unclassified_section(rows: list[dict], classes: ClassTable, geo: GeoOrigin | None, units: Units) -> str:
    """Things the labels called debris that are not physically of that class, or that the photos did not
    agree on: shown so that nothing is hidden, but with no mass or energy, since no class fits them."""
    largest = sorted(rows, key=lambda r: -r["volume_m3"])[:UNCLASSIFIED_LISTED]
    parts = ["<h2 class='flow'>Not ranked: objects that fit no debris class</h2>",
             f"<p>{len(rows)} object(s) were labelled as debris, but their size is not that of the class, most "
             "photos that see them do not agree on it, or the cloud holds too few of their points to tell. They "
             "are most likely something else (a curb, a vehicle, "
             "a precast box, a patch of dirt). Look at them on site if one could still be loose material."
             + (f" The largest {UNCLASSIFIED_LISTED} are listed; all are in {WorkDir.DEBRIS_TABLE}."
                if len(rows) > len(largest) else "") + "</p>",
             "<table><thead><tr><th>id</th><th class='l'>labelled as</th>"
             f"<th class='l'>where (local {units.label('position')})</th><th class='l'>lat, lon</th>"
             f"<th>footprint {units.label('area', html=True)}</th><th>height {units.label('length')}</th>"
             "<th class='l'>why not ranked</th></tr></thead><tbody>"]  # fmt: skip
    for r, lat_lon in zip(largest, _lat_lons(geo, largest), strict=True):
        try:
            label = classes.by_name(str(r.get("labelled_as", ""))).label
        except KeyError:
            label = str(r.get("labelled_as", ""))
        parts.append(f"<tr><td>{r['id']}</td><td class='l'>{html.escape(label)}</td>"
                     f"<td class='l'>{_where(r, units)}</td><td class='l'>{lat_lon}</td>"
                     f"<td>{units.num('area', r['footprint_m2'])}</td><td>{units.num('length', r['height_m'])}</td>"
                     f"<td class='l'>{html.escape(units.convert_text(str(r.get('unclassified_reason', ''))))}</td>"
                     "</tr>")  # fmt: skip
    parts.append("</tbody></table>")
    return "".join(parts)


def _where(row: dict, units: Units) -> str:
    """An object's local x, y on the site, in the units' length."""
    return f"{units.num('position', row['x'])}, {units.num('position', row['y'])}"


def write_report(workdir: str | os.PathLike[str], out: str | os.PathLike[str] | None = None,
                 classes: ClassTable | None = None, units: str | Units = "si") -> Path:  # fmt: skip
    """Write WORKDIR/report.html (or `out`) from a work dir that has been through measure and risk, its
    numbers in `units` ("si" or "us", io/units.py)."""
    units = units if isinstance(units, Units) else Units(units)
    work = WorkDir(workdir)
    out = Path(out) if out is not None else work.report
    classes = classes or load_classes()
    categories = load_categories()
    meta: dict = {}
    geo = None
    if work.risk.is_file():
        risk = read_ply(work.risk)
        meta, geo = risk.meta, risk.geo
    all_rows = read_table_for(work.debris_table, meta, work.risk) if meta else read_table(work.debris_table)
    # Objects that fit no class are listed apart and never ranked (stages/plausibility.py).
    unclassified = [r for r in all_rows if is_unclassified(r)]
    rows = [r for r in all_rows if not is_unclassified(r)]
    keys = [f"ke_cat{c.number}_J" for c in categories if all_rows and f"ke_cat{c.number}_J" in all_rows[0]]
    if all_rows and not keys:
        raise InputError(f"{work.debris_table}: no per-category energies (run `debris-twin risk` first)")
    run_info = json.loads(work.run_record.read_text()) if work.run_record.is_file() else {}
    design = keys[len(keys) // 2] if keys else None  # category 3: the first "major hurricane"

    ranked = sorted(rows, key=lambda r: urgency(r["flies_from_cat"], r[design] if design else 0.0))
    # Objects that may reach past the cloud (measure warns of them too): their volume is likely a lower bound.
    partial = {o.get("id") for o in meta.get("objects") or []
               if may_extend_beyond_cloud(float(o.get("unsurveyed_share", 0.0)))}  # fmt: skip
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>Wind-borne debris report</title>"
             f"<style>{STYLE}</style></head><body>"]  # fmt: skip
    survey_date = _survey_date(_reconstruction(work))  # reads the photos' EXIF where nothing recorded it
    parts += _summary_parts(work, rows, unclassified, ranked, meta, classes, geo, units, survey_date)
    parts += _ranked_parts(rows, ranked, partial, keys, classes, geo, units)
    if unclassified:
        parts.append(_unclassified_section(unclassified, classes, geo, units))
    parts += _totals_parts(rows, keys, classes, units)
    parts += _heatmap_parts(work)
    parts += _closing_parts(work, rows, meta, run_info, geo, classes, units, survey_date)
    with atomic_write(out, "w") as handle:
        handle.write("\n".join(parts))
    return out


def _summary_parts(work: WorkDir, rows: list[dict], unclassified: list[dict], ranked: list[dict], meta: dict,
                   classes: ClassTable, geo: GeoOrigin | None, units: Units,
                   survey_date: str) -> list[str]:  # fmt: skip
    """The page's head: what was found, when and where it was surveyed, the first thing to secure, and the
    site overview (or why there is none)."""
    parts = []
    total_mass = sum(r["mass_kg"] for r in rows)
    parts.append("<h1>Wind-borne debris on the jobsite</h1>")
    not_ranked = f" ({len(unclassified)} more fit no debris class: listed apart)" if unclassified else ""
    parts.append(f"<p class='sub'>{len(rows)} loose objects found, {units.text('mass', total_mass)} in "
                 f"all{not_ranked}. Risk model: {html.escape(str(meta.get('risk_model', 'paper')))}.</p>")  # fmt: skip
    parts.append(f"<p class='sub'>Survey date: {html.escape(survey_date)}. "
                 f"Coordinate system: {_crs_text(geo)}.</p>")  # fmt: skip
    if ranked:
        first = ranked[0]
        parts.append(
            "<div class='box'><b>Secure first:</b> "
            f"{html.escape(classes.by_name(first['class']).label)} #{first['id']} "
            f"at ({_where(first, units)}) {units.label('position')}, "
            f"{units.text('mass', first['mass_kg'])}, airborne from category {int(first['flies_from_cat']) or '5+'} "
            f"({units.text('speed', float(first['u_flight_mps']))}).</div>"
        )
    overview = next((p for p in (work.renders / "oblique_class.png", work.renders / "top_class.png")
                     if p.is_file()), None)  # fmt: skip
    if missing := renders_missing(work.root):
        # Renders left from an earlier run show an earlier cloud: none rather than the wrong one.
        overview = None
        parts.append(f"<div class='box'><b>The site renders are missing:</b> {html.escape(missing)}. The list, "
                     "the heatmaps and the exports are complete without them.</div>")  # fmt: skip
    if overview is not None:
        parts.append(f"<figure><img src='{_embed_png(overview)}' alt='site overview'>"
                     "<figcaption>The site, debris coloured by class.</figcaption></figure>")  # fmt: skip
    return parts


def _ranked_parts(rows: list[dict], ranked: list[dict], partial: set, keys: list[str], classes: ClassTable,
                  geo: GeoOrigin | None, units: Units) -> list[str]:  # fmt: skip
    """The action list: every ranked object, the weakest storm that moves it first."""
    parts = ["<h2 class='first'>What to secure or remove, in order</h2>"]
    if not rows:
        # A clean survey is a result too, but not a clearance: say what it can and cannot vouch for.
        parts.append("<div class='box'><b>No loose debris of the classes this tool knows (plywood, metal girders, "
                     "PVC and steel pipes, portable toilets) was found in what the photos show.</b> That is not a "
                     "clearance: debris under other objects, inside buildings or under trees, and other kinds of "
                     "loose material, are not looked for. Walk the site before the storm.</div>")  # fmt: skip
    parts.append("<p>Ranked by the lowest hurricane category at which the object becomes airborne, then by its "
                 "kinetic energy at category 3. Tie down, weigh down, bring inside or remove.</p>")  # fmt: skip
    # The header repeats on every printed page of a long list.
    parts.append("<table class='ranked'><thead><tr><th>rank</th><th>id</th><th class='l'>what</th>"
                 f"<th class='l'>where (local {units.label('position')})</th><th class='l'>lat, lon</th>"
                 f"<th>mass {units.label('mass')}</th><th>volume {units.label('volume', html=True)}</th>"
                 "<th>flies from</th>"
                 + "".join(f"<th>KE {k[3:-2].replace('cat', 'cat ')}</th>" for k in keys)
                 + "</tr></thead><tbody>")  # fmt: skip
    for rank, (r, lat_lon) in enumerate(zip(ranked, _lat_lons(geo, ranked), strict=True), start=1):
        flies = int(r["flies_from_cat"])
        css = "urgent" if flies in (1, 2) else ("high" if flies == 3 else "")
        label = html.escape(classes.by_name(r["class"]).label)
        if r["id"] in partial:
            label += "<br><small>at the edge of the survey: may be larger</small>"
        parts.append(
            f"<tr class='{css}'><td>{rank}</td><td>{r['id']}</td><td class='l'>{label}</td>"
            f"<td class='l'>{_where(r, units)}</td><td class='l'>{lat_lon}</td>"
            f"<td>{units.num('mass', r['mass_kg'])}</td>"
            f"<td>{units.num('volume', r['volume_m3'])} &plusmn; {units.num('volume', r['volume_err_m3'])}</td>"
            f"<td>{'cat ' + str(flies) if flies else 'above cat 5'} "
            f"({units.text('speed', float(r['u_flight_mps']))})</td>"
            + "".join(f"<td>{units.energy(float(r[k]), html=True)}</td>" for k in keys) + "</tr>"
        )
    parts.append("</tbody></table>")
    return parts


def _totals_parts(rows: list[dict], keys: list[str], classes: ClassTable, units: Units) -> list[str]:
    """Objects, volume and mass per class, and the energy per category as a bar plot."""
    parts = ["<h2>Totals per class</h2><table><tr><th class='l'>class</th><th>objects</th>"
             f"<th>volume {units.label('volume', html=True)}</th><th>mass {units.label('mass')}</th></tr>"]  # fmt: skip
    for debris in classes.debris:
        of = [r for r in rows if r["class"] == debris.name]
        if of:
            volume, mass = sum(r["volume_m3"] for r in of), sum(r["mass_kg"] for r in of)
            parts.append(f"<tr><td class='l'>{html.escape(debris.label)}</td><td>{len(of)}</td>"
                         f"<td>{units.num('volume', volume, '.2f' if not units.us else '.1f')}</td>"
                         f"<td>{units.num('mass', mass)}</td></tr>")  # fmt: skip
    parts.append("</table>")
    if rows and keys:
        parts.append(f"<figure><img src='{_category_plot(rows, classes, keys, units)}' alt='energy by category'>"
                     "</figure>")  # fmt: skip
    return parts


def _heatmap_parts(work: WorkDir) -> list[str]:
    """The heatmap of each category risk drew (not the one of a single wind speed)."""
    heatmaps = [p for p in work.heatmaps() if p != work.heatmap_ke]
    if not heatmaps:
        return []
    parts = ["<h2>Heatmaps per hurricane category</h2><p>Kinetic energy each location's debris "
             "would carry if wind-borne, on one logarithmic scale for all categories.</p>"]
    parts.append("<div class='grid'>")
    for path in heatmaps:
        parts.append(f"<figure><img src='{_embed_png(path)}' alt='{path.stem}'><figcaption>{path.stem}"
                     "</figcaption></figure>")  # fmt: skip
    parts.append("</div>")
    return parts


def _closing_parts(work: WorkDir, rows: list[dict], meta: dict, run_info: dict, geo: GeoOrigin | None,
                   classes: ClassTable, units: Units, survey_date: str) -> list[str]:  # fmt: skip
    """Method and limits, the measurement's warnings, how good the survey is, and the run's provenance."""
    grid = float(meta.get("grid_size_m", 0.05))
    grid_text = f"{grid:g} m" if not units.us else units.text("small", grid)
    parts = ["<h2>Method and limits</h2><ul>"
             + ("<li>Units: US customary (ft, lb, mph, ft&middot;lbf; 1 ft = 0.3048 m, 1 lb = 0.45359237 kg, "
                "1 mph = 0.44704 m/s, 1 ft&middot;lbf = 1.3558 J). The files this report is made from "
                f"({WorkDir.DEBRIS_TABLE}, the clouds, the exports) are in SI units.</li>" if units.us else "")
             + "<li>Volume: the 2.5D envelope over the registered ground (V = GS&sup2; &times; sum of heights), "
             f"grid {grid_text}; &plusmn; is one standard deviation from where the outline "
             f"is{_outline_text(meta, units)}, the ground fit, surface noise, the share of cells the cameras did not "
             f"see{' and the scale' if meta.get('scale_sigma') is not None else ''}.</li>"
             "<li>Mass: bulk density per envelope volume from the class table; a stack or bundle counts whole.</li>"
             "<li>Energy (paper model): KE = &frac12; m U&sup2; at the category's lower-bound 1-minute wind; it "
             "is an upper bound: it assumes the whole object flies at the full wind speed. The flight model "
             "(debris-twin risk --model flight) counts one sheet or pipe at its missile speed, only once it "
             "can lift.</li>"
             f"<li>{_labels_text(work, run_info, classes)}</li>"
             "<li>What the camera could not see is not in the twin: debris under other objects, inside "
             "buildings or under trees is missed. Objects of one class that touch are counted as one.</li>"
             "<li>Flight speeds assume nothing holds the object but its weight; ties and ballast raise them.</li>"
             "</ul>"]  # fmt: skip
    cautions = [units.convert_text(str(w)) for w in [*(meta.get("warnings") or []), *_georef_warnings(work)]]
    if cautions:
        parts.append("<h2 class='flow'>Warnings from the measurement</h2><ul>"
                     + "".join(f"<li>{html.escape(w)}</li>" for w in cautions) + "</ul>")  # fmt: skip
    survey = _survey_items(work, meta, units)
    if survey:
        parts.append("<h2 class='flow'>How good the survey is</h2><ul>"
                     + "".join(f"<li>{item}</li>" for item in survey) + "</ul>")  # fmt: skip
    parts.append("<h2 class='flow'>Provenance</h2><table>")
    provenance = {"work dir": str(work.root), "survey date": survey_date,
                  "ground slope (deg)": meta.get("ground_slope_deg"), "objects": len(rows), "units shown": units.system}
    provenance.update({k: v for k, v in run_info.items() if not isinstance(v, (dict, list))})
    for key, value in provenance.items():
        if value is not None:
            parts.append(f"<tr><td class='l'>{html.escape(str(key))}</td>"
                         f"<td class='l'>{html.escape(str(value))}</td></tr>")  # fmt: skip
    # The coordinate system as named above (already escaped), and the origin as the files hold it (CRS units).
    parts.append(f"<tr><td class='l'>coordinate system</td><td class='l'>{_crs_text(geo)}</td></tr>")
    if geo is not None:
        parts.append("<tr><td class='l'>geographic origin (as in the files)</td>"
                     f"<td class='l'>{html.escape(geo.to_json())}</td></tr>")  # fmt: skip
    parts.append("</table></body></html>")
    return parts
