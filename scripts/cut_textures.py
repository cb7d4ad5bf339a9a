"""Cut the ground texture tiles in addon/site/textures/ from the Brighton Beach survey (run by hand).

    .venv/bin/python scripts/cut_textures.py --source BRIGHTON_BEACH/images

The source is a real drone survey (DJI Phantom 3, about 40 m above a lakeside park, 18 JPEGs
downscaled to 1600 x 900, about 5.25 cm a pixel; BSD 2-Clause, copyright (c) 2017 Piero Toffanin,
see its README and LICENSE). Each tile is a plain crop at full resolution (no scaling, no colour
change), saved as JPEG quality 90, and NOTICE.md beside the tiles names the photo and the box of
each. Only this script reads the survey; the product reads the tiles that ship in the repository.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "addon" / "site" / "textures"
GSD_M = 0.0525  # metres a pixel of the downscaled survey (84 m footprint over 1600 px)

# name: (photo, (left, top, right, bottom) in pixels of the 1600 x 900 photo, what it shows)
TILES = {
    "grass": ("DJI_0031.JPG", (230, 420, 590, 780), "mown lawn with mower stripes"),
    "asphalt": ("DJI_0033.JPG", (625, 550, 785, 678), "worn asphalt of a park road, cracks, no shadow"),
    "gravel": ("DJI_0033.JPG", (1500, 90, 1600, 250), "reddish crushed-stone gravel of a parking area"),
}

NOTICE_HEAD = """# Ground texture tiles

Cut by `scripts/cut_textures.py` from the Brighton Beach drone survey: a lakeside park in Duluth, MN,
flown 2016-06-23 with a DJI Phantom 3 Professional, the 18 photos downscaled to 1600 x 900 (about
5.25 cm a pixel). Source: the public repository pierotofy/drone_dataset_brighton_beach.

Each tile is a crop at that resolution, unscaled, JPEG quality 90. The materials (addon/site/materials.py)
repeat a tile mirrored at its true ground size (pixels x 5.25 cm).

| tile | photo | box (left, top, right, bottom) px | ground size | shows |
|---|---|---|---|---|
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=Path, required=True, help="the Brighton Beach survey's images folder")
    args = parser.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, (photo, box, what) in TILES.items():
        with Image.open(args.source / photo) as im:
            if im.size != (1600, 900):
                print(f"{photo}: expected 1600 x 900, got {im.size}", file=sys.stderr)
                return 1
            tile = im.convert("RGB").crop(box)
        tile.save(OUT / f"{name}.jpg", quality=90)
        w, h = tile.size
        rows.append(f"| {name}.jpg | {photo} | {box} | {w * GSD_M:.1f} x {h * GSD_M:.1f} m ({w} x {h} px) | {what} |")
    (OUT / "NOTICE.md").write_text(NOTICE_HEAD + "\n".join(rows) + "\n\nLicence: BSD 2-Clause, see LICENSE.\n")
    # The survey's own licence, word for word (the tiles are its photos).
    (OUT / "LICENSE").write_text((args.source.parent / "LICENSE").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
