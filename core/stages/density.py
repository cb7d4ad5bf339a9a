"""How dense the stereo is: the size of the dense images, chosen from the ground sample and the measuring grid.

The cloud is for measuring on a grid (`measure --grid-size`, 5 cm by default), so the dense images
are sized for that grid, not for the finest the photos allow: their ground sample aims at
1/POINTS_PER_CELL_SIDE of the grid's side. Two dense pixels per side of a cell give up to 4 points
per cell, fewer where the stereo leaves pixels out: on the demo (photos at 3.04 cm, used whole) the
fused points lie 3.5 cm apart (median nearest neighbour), 2 per cell. The envelope needs points in
the cells along an object's edge, and coarser was measured to cost volume: on the case study, dense
images at 1120 px instead of the aim's 1480 lost the stacks' edge cells (-9 to -20 %; README, `run`).
Photos coarser than the aim are used at their full size, and measure warns where the grid is then
too fine for the points. `--dense-size` overrides the rule.
"""

from __future__ import annotations

POINTS_PER_CELL_SIDE = 2  # dense pixels per side of a measuring cell; see above
UNSCALED_SIZE = 1600  # px: a reconstruction without metres has no ground sample to size by
MIN_SIZE = 400  # px: below this the stereo has too little to match


def dense_size(requested: int | None, gsd: dict, unscaled: bool, grid_m: float, fallback: int) -> tuple[int, dict]:
    """The longest side of the dense images and the record of why (for reconstruction.json).

    `gsd`: {"per_pixel": ground per photo pixel (m), "image_size": the photos' longest side (px)};
    `fallback`: the size to take as the photos' when the reconstruction does not say."""
    full = int(gsd.get("image_size") or fallback)
    per_pixel = gsd.get("per_pixel")
    record: dict = {"photos_px": full, "grid_m": grid_m, "points_per_cell_side": POINTS_PER_CELL_SIDE}
    if requested is not None:
        size = min(requested, full)
        capped = f", at most the photos' {full} px" if size < requested else ""
        record["reason"] = f"--dense-size {requested}{capped}"
        return size, {"px": size, **record}
    if unscaled or not per_pixel:
        size = min(full, UNSCALED_SIZE)
        record["reason"] = (f"no ground sample in metres (the reconstruction is not to scale): {size} px, at most "
                            f"{UNSCALED_SIZE}")  # fmt: skip
        return size, {"px": size, **record}
    per_pixel = float(per_pixel)
    aim = grid_m / POINTS_PER_CELL_SIDE
    scale = min(1.0, per_pixel / aim)
    size = int(max(min(full, MIN_SIZE), round(full * scale)))
    dense_sample = per_pixel * full / size
    record.update(photos_ground_sample_m=round(per_pixel, 5), aim_m=aim, ground_sample_m=round(dense_sample, 5))
    if scale >= 1.0:
        record["reason"] = (f"the photos' full {full} px: their ground sample, {100 * per_pixel:.2f} cm, is no finer "
                            f"than the aim of {100 * aim:.2f} cm ({POINTS_PER_CELL_SIDE} per side of the "
                            f"{100 * grid_m:g} cm measuring grid)")  # fmt: skip
    else:
        record["reason"] = (f"{size} of the photos' {full} px: a ground sample of {100 * dense_sample:.2f} cm, "
                            f"{POINTS_PER_CELL_SIDE} per side of the {100 * grid_m:g} cm measuring grid; the photos' "
                            f"{100 * per_pixel:.2f} cm would give {(full / size) ** 2:.1f} times the points and no "
                            "better volumes")  # fmt: skip
        if size > round(full * scale):
            record["reason"] += f" (at least {MIN_SIZE} px, for the stereo to match)"
    return size, {"px": size, **record}


def kept(record: dict, size: int) -> dict:
    """The record once the workspace's own dense size, within a few percent of the chosen one, is kept."""
    if size == record["px"]:
        return record
    return {**record, "px": size, "reason": f"{record['reason']}; the workspace's {size} px kept (within 5 %: a new "
                                            "georeference of the same model, no new stereo)"}  # fmt: skip


__all__ = ["MIN_SIZE", "POINTS_PER_CELL_SIDE", "UNSCALED_SIZE", "dense_size", "kept"]
