"""Compare a run with a synthetic site's truth: volumes per object, 3D label confusion, misses, scale.

Both sides are brought into the site's local frame through their geographic origins, then the run
through the similarity of its camera centres onto the true ones: the run is fitted to noisy GPS, so
its frame can be a metre off and about 1 % off in scale, which is the georeferencing's error and
not the measuring's. Objects match by class and plan distance (nearest first, within `match_m`),
3D labels by the nearest true point within 10 cm. The scale error is that similarity's. Each matched
object's `map_distance_m` is the same comparison from debris.csv's latitude and longitude: how far from
the truth the table puts it on the map once the GPS's error (the similarity) is taken out.

The ranking compares the action list (the report's order: the weakest category that moves an
object first, then its energy at category 3) with the list the true objects would give, run
through the same risk model with their true volumes, masses and lengths. Pairs that trade places
are listed with the ratio of their true energies, so a swap of near-equals reads as such.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.georef import LocalFrame, ransac_similarity, umeyama
from ..io.atomic import atomic_write
from ..io.cameras import read_model
from ..io.debris_table import is_unclassified, read_table_for
from ..io.plyio import GeoOrigin, read_ply
from ..io.tables import ClassTable, load_categories, load_classes
from ..pipeline.workdir import WorkDir
from ..stages.export import is_georeferenced, local_to_lonlat
from ..stages.risk import flies_from_category, kinetic_energy, missile_of, urgency


def _to_site(points: np.ndarray, run_geo: GeoOrigin | None, site_geo: GeoOrigin, where: str) -> np.ndarray:
    """The run's local points in the site's east-north-up frame, through WGS84 (either form of origin)."""
    if not is_georeferenced(run_geo):
        raise InputError(f"{where}: no geographic origin; cannot compare with the site's truth")
    lon, lat, h = local_to_lonlat(run_geo, points, where)
    return LocalFrame.from_geo_origin(site_geo).enu_from_geodetic(lat, lon, h)


def _map_distances(objects: list[dict], rows: list[dict], true_objects: list[dict], run_geo: GeoOrigin | None,
                   site_geo: GeoOrigin, sim: object | None, where: str) -> None:  # fmt: skip
    """Each matched object's `map_distance_m`: from where debris.csv's latitude and longitude put it (in the
    site's frame, through the camera similarity like the rest of the run) to its true position, in plan.
    The table's own numbers, not its local x, y: what a GIS user of the table gets. Heights, which the
    table does not give, are the run's (they move a point in plan by micrometres here)."""
    by_id = {r["id"]: r for r in rows}
    by_name = {o["name"]: o for o in true_objects}
    located = [o for o in objects if by_id[o["id"]]["latitude"] is not None]
    if not located:
        return
    chosen = [by_id[o["id"]] for o in located]
    _, _, h = local_to_lonlat(run_geo, np.array([[r["x"], r["y"], r["z"]] for r in chosen]), where)
    lat = np.array([r["latitude"] for r in chosen])
    lon = np.array([r["longitude"] for r in chosen])
    site = LocalFrame.from_geo_origin(site_geo).enu_from_geodetic(lat, lon, h)
    if sim is not None:
        site = sim.apply(site)
    for obj, p in zip(located, site, strict=True):
        true_xy = np.asarray(by_name[obj["truth"]]["pose"]["position_m"][:2], np.float64)
        obj["map_distance_m"] = round(float(np.hypot(*(p[:2] - true_xy))), 4)


def _camera_centres(model_dir: Path) -> dict[str, np.ndarray]:
    return {Path(view.name).name: view.center for view in read_model(model_dir)}


def _ranking(objects: list[dict], rows: list[dict], truth: dict, classes: ClassTable, risk_meta: dict) -> dict | None:
    """The run's action-list order of the matched objects against the order their truth gives."""
    categories = load_categories()
    design = categories[len(categories) // 2]
    key = f"ke_cat{design.number}_J"
    if len(objects) < 2 or not rows or key not in rows[0]:
        return None
    model = str(risk_meta.get("risk_model", "paper"))
    distance = float(risk_meta.get("flight_distance_m", 10.0))
    by_id = {r["id"]: r for r in rows}
    by_name = {o["name"]: o for o in truth["objects"]}
    run_key, true_key, true_ke = {}, {}, {}
    for obj in objects:
        row, true = by_id[obj["id"]], by_name[obj["truth"]]
        debris = classes.by_name(true["class"])
        mass = float(true["mass_kg"])
        missile = missile_of(debris, float(true["envelope_volume_m3"]), mass, float(true["dimensions_m"]["length"]))
        ke = kinetic_energy(model, debris, mass, missile, design.lower_mps, distance)
        true_ke[obj["truth"]] = ke
        true_key[obj["truth"]] = urgency(flies_from_category(missile.u_flight_mps, categories), ke)
        run_key[obj["truth"]] = urgency(row["flies_from_cat"], row[key])
    run_order = sorted(run_key, key=lambda n: run_key[n])
    true_order = sorted(true_key, key=lambda n: true_key[n])
    position = {n: i for i, n in enumerate(run_order)}
    swaps = []
    for i, first in enumerate(true_order):
        for second in true_order[i + 1 :]:
            if position[first] > position[second]:
                ratio = true_ke[first] / true_ke[second] if true_ke[second] > 0 else float("inf")
                swaps.append({"should_be_first": first, "listed_first": second,
                              "true_flies_from": [true_key[first][0] % 99, true_key[second][0] % 99],
                              "run_flies_from": [run_key[first][0] % 99, run_key[second][0] % 99],
                              "true_energy_ratio": round(ratio, 4)})  # fmt: skip
    pairs = len(true_order) * (len(true_order) - 1) // 2
    return {"risk_model": model, "run_order": run_order, "true_order": true_order,
            "pairs_in_order": 1 - len(swaps) / pairs, "swaps": swaps}  # fmt: skip


def stated_error_coverage(objects: list[dict], min_volume_m3: float = 0.1) -> dict | None:
    """How honest the stated one-sigma volume errors are: the share of objects (of `min_volume_m3` or
    more) whose error is within one and within two of them; 0.68 and 0.95 if they are."""
    big = [o for o in objects if o["true_volume_m3"] >= min_volume_m3]
    if not big:
        return None
    z = np.array([abs(o["volume_m3"] - o["true_volume_m3"]) / max(o["volume_err_m3"], 1e-12) for o in big])
    return {"objects": len(big), "min_volume_m3": min_volume_m3, "within_1_sigma": float(np.mean(z <= 1.0)),
            "within_2_sigma": float(np.mean(z <= 2.0))}  # fmt: skip


MAX_CAMERA_OFF_M = 1.0  # a camera centre of a run of the site from its true one, after a similarity


def _check_rendered(sitedir: Path) -> None:
    """A site whose render was interrupted has its truth for every object but photos of only part of the
    site: a run on it would be judged against objects no photo shows (all "missed")."""
    from ..synth.site_spec import site_render_complete

    if site_render_complete(sitedir) is False:
        photos = len(list((sitedir / "images").glob("*.jpg")))
        views = json.loads((sitedir / "truth" / "site.json").read_text()).get("images", "?")
        raise InputError(f"{sitedir}: the site's render is not finished ({photos} of {views} photos); run "
                         "scripts/make_site.py on it again to finish it, then compare")  # fmt: skip


def evaluate(workdir: str | os.PathLike[str], sitedir: str | os.PathLike[str], classes: ClassTable | None = None,
             match_m: float = 1.5) -> dict:  # fmt: skip
    """The run in `workdir` against the truth of the synthetic site in `sitedir` (the module docstring says how);
    written to the work folder's evaluation.json and returned."""
    work, sitedir = WorkDir(workdir), Path(sitedir)
    classes = classes or load_classes()
    truth_path = sitedir / "truth" / "objects.json"
    if not truth_path.is_file():
        raise InputError(f"{truth_path}: no such file (not a synthetic site)")
    _check_rendered(sitedir)
    truth = json.loads(truth_path.read_text())
    site_geo = GeoOrigin(**truth["geo_origin"])
    run_path = work.risk if work.risk.is_file() else work.measured
    measured = read_ply(run_path)
    all_rows = read_table_for(work.debris_table, measured.meta, run_path)
    # An unclassified object is not claimed as debris (stages/plausibility.py): it is neither a find nor
    # a false object, and a true object that only such an object covers is missed.
    rows = [r for r in all_rows if not is_unclassified(r)]
    unclassified = [r["id"] for r in all_rows if is_unclassified(r)]
    # risk.ply is measured.ply with the energies added: the same georeference, and the risk options.
    run_xyz = np.array([[r["x"], r["y"], r["z"]] for r in rows]).reshape(-1, 3)
    run_site = _to_site(run_xyz, measured.geo, site_geo, str(run_path)) if len(rows) else run_xyz
    true_objects = [o for o in truth["objects"] if o["is_debris"]]
    sim, georef = _camera_similarity(work, sitedir, measured.geo, site_geo)
    if sim is not None and len(rows):
        run_site = sim.apply(run_site)
    objects, offsets, missed, false = _match_objects(true_objects, rows, run_site, match_m, sim)
    _map_distances(objects, rows, true_objects, measured.geo, site_geo, sim, str(run_path))

    result: dict = {"objects": sorted(objects, key=lambda o: o["truth"]), "missed": missed, "false_objects": false,
                    "unclassified_objects": unclassified, **georef}  # fmt: skip
    cloud_path = sitedir / "truth" / "cloud.ply"
    if cloud_path.is_file() and work.labelled.is_file():
        result.update(_label_comparison(cloud_path, work.labelled, site_geo, sim, offsets, classes))
    if run_path == work.risk:
        ranking = _ranking(objects, rows, truth, classes, measured.meta)
        if ranking is not None:
            result["ranking"] = ranking
    errors = [abs(o["volume_error"]) for o in objects]
    map_distances = [o["map_distance_m"] for o in objects if "map_distance_m" in o]
    result["summary"] = {"matched": len(objects), "missed": len(missed), "false": len(false),
                         "unclassified": len(unclassified),
                         "median_abs_volume_error": float(np.median(errors)) if errors else None,
                         "max_map_distance_m": max(map_distances) if map_distances else None,
                         "stated_error": stated_error_coverage(objects)}  # fmt: skip
    with atomic_write(work.evaluation, "w") as handle:
        json.dump(result, handle, indent=2)
    return result


def _camera_similarity(work: WorkDir, sitedir: Path, run_geo: GeoOrigin | None,
                       site_geo: GeoOrigin) -> tuple[object | None, dict]:  # fmt: skip
    """The similarity of the run's camera centres onto the true ones (None without both sets of cameras or
    three photos in common), and its scale error and the cameras' median offset before it."""
    # The run is georeferenced from noisy GPS: with few photos its frame can sit a metre or more off
    # the truth's, and 1 % off in scale. The similarity of its camera centres onto the true ones takes
    # that out before objects and points are paired (without it, the match distance would have to
    # swallow the GPS error).
    true_cams = sitedir / "truth" / "cameras"
    if not (work.sparse.is_dir() and true_cams.is_dir()):
        return None, {}
    run_c, true_c = _camera_centres(work.sparse), _camera_centres(true_cams)
    names = sorted(set(run_c) & set(true_c))
    if len(names) < 3:
        return None, {}
    src = _to_site(np.array([run_c[n] for n in names]), run_geo, site_geo, WorkDir.SPARSE)
    dst = np.array([true_c[n] for n in names])
    # SfM's cameras agree with the true ones to centimetres once the GPS's offset and scale are
    # taken out; most of them metres off means the run is of another site (or another flight
    # with the same names). Fitted robustly, so that a bad run's few lost cameras neither drag
    # the fit nor stop the evaluation that is to show them.
    try:
        sim, fits = ransac_similarity(src, dst, MAX_CAMERA_OFF_M)
    except InputError:  # one flight line: no rotation about it to find; fitted as before
        sim, fits = umeyama(src, dst, with_scale=True), None
    if fits is not None and fits.mean() < 0.5:
        raise InputError(f"{work.root}: its cameras do not fit {sitedir}'s: {int(fits.sum())} of the "
                         f"{len(names)} photos of the same names within {MAX_CAMERA_OFF_M:g} m after the best "
                         "similarity; is it a run of this site?")  # fmt: skip
    return sim, {"scale_error": float(sim.scale - 1),
                 "camera_offset_m": float(np.median(np.linalg.norm(src - dst, axis=1)))}  # fmt: skip


def _match_objects(true_objects: list[dict], rows: list[dict], run_site: np.ndarray, match_m: float,
                   sim: object | None) -> tuple[list[dict], list[np.ndarray], list[str], list[int]]:  # fmt: skip
    """Objects paired by class and plan distance, nearest first, within `match_m`: the pairs, their plan
    offsets (truth minus run), the true objects missed and the run's false ones. With the camera similarity
    `sim`, each pair's volume error also at the true scale."""
    pairs = []
    for ti, obj in enumerate(true_objects):
        for ri, row in enumerate(rows):
            if row["class"] == obj["class"]:
                d = float(np.hypot(*(run_site[ri, :2] - np.asarray(obj["pose"]["position_m"][:2]))))
                if d <= match_m:
                    pairs.append((d, ti, ri))
    matched_t, matched_r, objects, offsets = set(), set(), [], []
    for d, ti, ri in sorted(pairs):
        if ti in matched_t or ri in matched_r:
            continue
        matched_t.add(ti)
        matched_r.add(ri)
        offsets.append(np.asarray(true_objects[ti]["pose"]["position_m"][:2]) - run_site[ri, :2])
        obj, row = true_objects[ti], rows[ri]
        true_v = float(obj["envelope_volume_m3"])
        objects.append({
            "truth": obj["name"], "id": row["id"], "class": obj["class"], "distance_m": round(d, 3),
            "true_volume_m3": true_v, "volume_m3": row["volume_m3"], "volume_error": row["volume_m3"] / true_v - 1,
            "volume_err_m3": row["volume_err_m3"],
        })  # fmt: skip
        if sim is not None:
            # The measuring's own error: the volume had the georeference's scale been right.
            objects[-1]["volume_error_true_scale"] = row["volume_m3"] * sim.scale**3 / true_v - 1
    missed = [true_objects[i]["name"] for i in range(len(true_objects)) if i not in matched_t]
    false = [rows[i]["id"] for i in range(len(rows)) if i not in matched_r]
    return objects, offsets, missed, false


def _label_comparison(cloud_path: Path, labelled: Path, site_geo: GeoOrigin, sim: object | None,
                      offsets: list[np.ndarray], classes: ClassTable) -> dict:  # fmt: skip
    """The run's 3D labels against the true cloud's, point by point (nearest true point within 10 cm):
    confusion, accuracy and IoU per class, once the run is aligned on the truth."""
    from scipy.spatial import cKDTree

    result: dict = {}
    true_cloud, run_cloud = read_ply(cloud_path), read_ply(labelled)
    pts = _to_site(run_cloud.xyz, run_cloud.geo, site_geo, str(labelled))
    # The run sits a GPS error away from the truth, in position and in scale: a 1 % scale error
    # puts the points at the edge of a 30 m site 15 cm off, past the pairing distance. The
    # similarity of the camera centres takes both out; the objects' offset only the shift.
    shift = np.zeros(3)
    if sim is not None:
        aligned, alignment = sim.apply(pts), "camera similarity"
        shift = sim.apply(pts.mean(axis=0)) - pts.mean(axis=0)
    else:
        if offsets:
            shift[:2] = np.median(np.array(offsets), axis=0)
        aligned, alignment = pts + shift, "object offsets"
    dist, index = cKDTree(true_cloud.xyz).query(aligned, k=1, workers=-1)
    near = dist < 0.1
    ids = [c.id for c in classes.classes]
    confusion = np.zeros((len(ids), len(ids)), dtype=np.int64)
    t_cls = np.asarray(true_cloud.points["class"])[index[near]]
    r_cls = np.asarray(run_cloud.points["class"])[near]
    np.add.at(confusion, (np.searchsorted(ids, t_cls), np.searchsorted(ids, r_cls)), 1)
    names = [classes[i].name for i in ids]
    result["label_confusion"] = {"classes": names, "rows_truth_cols_run": confusion.tolist()}
    result["label_accuracy"] = float(np.trace(confusion) / max(confusion.sum(), 1))
    # Most points are ground, so the accuracy says little about the debris: IoU per class does.
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - np.diag(confusion)
    iou = np.where(union > 0, np.diag(confusion) / np.maximum(union, 1), np.nan)
    result["label_iou"] = {n: (None if np.isnan(v) else float(v)) for n, v in zip(names, iou, strict=True)}
    debris_iou = [v for c, v in zip(classes.classes, iou, strict=True) if c.id != 0 and not np.isnan(v)]
    result["debris_label_iou_mean"] = float(np.mean(debris_iou)) if debris_iou else None
    result["points_compared"] = int(near.sum())
    result["points_compared_share"] = float(near.mean()) if len(near) else 0.0
    result["label_alignment"] = alignment
    result["plan_offset_m"] = float(np.hypot(*shift[:2]))
    return result

def summary_lines(result: dict) -> list[str]:
    """evaluate's console table: each matched object's volume against its truth, then the summary."""
    lines = [f"{'truth':<20} {'class':<16} {'true m3':>8} {'run m3':>8} {'error':>7}"]
    for o in result["objects"]:
        lines.append(f"{o['truth']:<20} {o['class']:<16} {o['true_volume_m3']:>8.3f} {o['volume_m3']:>8.3f} "
                     f"{100 * o['volume_error']:>+6.1f}%")  # fmt: skip
    s = result["summary"]
    lines.append(f"matched {s['matched']}, missed {s['missed']}, false {s['false']}, unclassified "
                 f"{s.get('unclassified', 0)}; scale error "
                 f"{100 * result.get('scale_error', float('nan')):+.2f} %; 3D label accuracy "
                 f"{100 * result.get('label_accuracy', float('nan')):.1f} %, debris mean IoU "
                 f"{_or_nan(result.get('debris_label_iou_mean')):.2f}")  # fmt: skip
    if stated := s.get("stated_error"):
        lines.append(f"stated errors: {100 * stated['within_1_sigma']:.0f} % of the {stated['objects']} objects of "
                     f"{stated['min_volume_m3']} m3 or more within one sigma, {100 * stated['within_2_sigma']:.0f} % "
                     "within two (68 and 95 if honest)")  # fmt: skip
    return lines


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else value
