"""Benchmark the reconstruction: per-stage time and peak memory, and accuracy against a reference cloud.

    python scripts/bench_reconstruct.py                      # Brighton Beach, 18 images, vs model.laz
    python scripts/bench_reconstruct.py --images scenes/demo/images --geo scenes/demo/geo.txt \
        --reference scenes/demo/truth/cloud.ply

Runs `reconstruct` from scratch in a temporary work folder (or --workdir, which resumes), then
reports the dense point count, the mean offset from the reference before any alignment (which,
for two GPS-placed reconstructions, measures the GPS and focal length handling) and the median
cloud-to-cloud distance after a rigid ICP (target under 0.15 m on Brighton Beach). The distances
are to the nearest reference point, so they mean something only against a dense reference (a
synthetic site's truth/cloud.ply is sampled every 16 px: use tests/test_reconstruct_site.py there).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from debris_twin.geo.georef import LocalFrame
from debris_twin.io.plyio import PointCloud, read_ply
from debris_twin.stages.reconstruct import ReconstructOptions, reconstruct, with_options
from debris_twin.synth.cloudcompare import compare_clouds, to_epsg

ROOT = Path(__file__).resolve().parents[1]


def _default_data() -> Path:
    for base in (ROOT.parent / "shared", Path("/work/shared")):
        if (base / "data" / "brighton_beach").is_dir():
            return base / "data" / "brighton_beach"
    sys.exit("bench_reconstruct: shared/data/brighton_beach not found; give --images")


def _common_frame(path: Path, cloud: PointCloud) -> tuple[np.ndarray, np.ndarray]:
    """Reference and our points in one frame: the reference's UTM zone, or its local ENU frame."""
    if path.suffix.lower() in (".las", ".laz"):
        from debris_twin.io.lasio import las_to_cloud

        ref = las_to_cloud(path)
    else:
        ref = read_ply(path)
    if ref.geo is None or cloud.geo is None:
        return ref.xyz, cloud.xyz  # taken to be in the same local frame
    if ref.geo.epsg is not None:
        return to_epsg(ref.xyz, ref.geo, ref.geo.epsg), to_epsg(cloud.xyz, cloud.geo, ref.geo.epsg)
    frame, ours = LocalFrame.from_geo_origin(ref.geo), LocalFrame.from_geo_origin(cloud.geo)
    return ref.xyz, frame.enu_from_geodetic(*ours.geodetic_from_enu(cloud.xyz))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=Path, default=None)
    parser.add_argument("--reference", type=Path, default=None, help="reference cloud (.laz/.las/.ply)")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the work folder here (reruns resume)")
    parser.add_argument("--dense-size", type=int, default=None)
    parser.add_argument("--max-image-size", type=int, default=ReconstructOptions.max_image_size)
    parser.add_argument("--geo", type=str, default=None, help="geo.txt with the image positions")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()
    data = None if args.images else _default_data()
    images = args.images or data / "images"
    reference = args.reference or (data / "model.laz" if data else None)
    options = with_options(ReconstructOptions(), dense_size=args.dense_size, max_image_size=args.max_image_size,
                           geo=args.geo)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bench_reconstruct_") as tmp:
        work = args.workdir or Path(tmp) / "work"
        start = time.perf_counter()
        result = reconstruct(images, work, options, progress=True)
        total = time.perf_counter() - start
        out: dict = {"images": result.report["images"], "registered": len(result.registered),
                     "rejected": result.rejected, "total_s": round(total, 1), "stages": result.report["stages"],
                     "dense_size": result.report.get("dense", {}).get("size"),
                     "points": result.report.get("dense", {}).get("points"),
                     "georef": {k: result.report["georef"].get(k) for k in ("source", "rms_m", "inliers")},
                     "focal": result.report["sfm"]["cameras"]}  # fmt: skip
        print(f"\n{images}: registered {len(result.registered)} of {result.report['images']['found']}, "
              f"{out['points']} dense points at {out['dense_size']}, total {total:.1f} s")  # fmt: skip
        print(f"{'stage':<10} {'time s':>8} {'peak MB':>8}")
        for name, st in result.report["stages"].items():
            skipped = "  (skipped)" if st["skipped"] else ""
            print(f"{name:<10} {st['seconds']:>8.1f} {st['peak_rss_mb']:>8.0f}{skipped}")
        if reference is not None and result.fused is not None:
            t0 = time.perf_counter()
            ref_xyz, ours = _common_frame(reference, read_ply(result.fused))
            cmp = compare_clouds(ours, ref_xyz)
            centroid = ours.mean(axis=0)
            out["comparison"] = {
                "reference": str(reference), "reference_points": len(ref_xyz),
                "mean_offset_m": [round(float(v), 3) for v in cmp.mean_offset],
                "median_before_m": round(cmp.median_before, 4), "median_after_icp_m": round(cmp.median_after, 4),
                "p90_after_icp_m": round(cmp.p90_after, 4), "icp_rotation_deg": round(cmp.icp_rotation_deg, 3),
                "icp_shift_at_centroid_m": [round(float(v), 3) for v in cmp.icp.apply(centroid[None])[0] - centroid],
                "coverage_0.2m": round(cmp.coverage, 3), "seconds": round(time.perf_counter() - t0, 1),
            }  # fmt: skip
            c = out["comparison"]
            print(f"vs {reference.name} ({len(ref_xyz)} points): mean offset before alignment "
                  f"E {c['mean_offset_m'][0]:+.2f} N {c['mean_offset_m'][1]:+.2f} U {c['mean_offset_m'][2]:+.2f} m; "
                  f"median distance {c['median_before_m']:.3f} m before, {c['median_after_icp_m']:.3f} m after rigid "
                  f"ICP (p90 {c['p90_after_icp_m']:.3f} m, ICP rotation {c['icp_rotation_deg']:.2f} deg); "
                  f"{c['coverage_0.2m']:.0%} of the reference within 0.2 m")  # fmt: skip
        if args.json:
            args.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
