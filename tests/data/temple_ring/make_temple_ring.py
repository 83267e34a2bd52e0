"""Build this folder from the Middlebury ``templeRing`` data set (see README.md).

Usage: ``python make_temple_ring.py /path/to/templeRing`` (the folder with ``templeR_par.txt`` and the
47 ``templeR00NN.png`` images as published, 640 x 480 landscape). Writes ``temple_NN.png`` (46 grayscale
frames in ring order, turned upright and cropped) and ``cameras.json`` here.

What it does, exactly:

* **Order.** The 47 views are not stored in ring order. They are sorted by the angle of their camera centre
  about the ring's axis (the ring is planar: the third singular value of the centred centres is 1e-3 of the
  others). View 1 repeats view 30 (longitude -180 and 180: the same camera, a second exposure) and is
  dropped; the sequence starts after the one large gap (32 degrees, between views 5 and 41), so
  consecutive frames are 2.6 to 10.8 degrees apart (7.7 typical) and the 46 frames cover 328 degrees.
* **Upright.** In the published images the object lies on its side, and the views at latitude +82 degrees
  (16 of them) are turned 180 degrees against the others (README of the data set). Each image is rotated by a
  quarter turn so that the temple stands upright: ``numpy.rot90(image, 1)`` for latitude -82 and
  ``numpy.rot90(image, 3)`` for latitude +82. The camera follows the image: for ``rot90(., 1)`` the new pixel
  is (x', y') = (v, 639 - u), so the new camera rows are (r2, -r1, r3), t' = (t2, -t1, t3),
  fx' = fy, fy' = fx, cx' = cy, cy' = 639 - cx; for ``rot90(., 3)`` it is (x', y') = (479 - v, u), rows
  (-r2, r1, r3), t' = (-t2, t1, t3), cx' = 479 - cy, cy' = cx.
* **Crop.** Rows 20 to 555 and columns 24 to 455 of the 480 x 640 upright frame (432 x 536 pixels), which
  hold the projection of the data set's bounding box in every view; cx and cy shift by -24 and -20.
* **Grayscale.** PIL's ``convert("L")`` (ITU-R 601 luma), saved as optimised 8-bit PNG.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

CROP = (20, 556, 24, 456)  # rows, columns (end exclusive) of the upright 480 x 640 frame


def main(src: str) -> None:
    """Write the frames and ``cameras.json`` next to this script from the templeRing folder ``src``."""
    src_dir = Path(src)
    out = Path(__file__).resolve().parent
    lines = (src_dir / "templeR_par.txt").read_text().split("\n")[1:]
    par = {ln.split()[0]: np.array(ln.split()[1:], dtype=np.float64) for ln in lines if ln.strip()}
    names = sorted(par)
    centres = np.array([-par[n][9:18].reshape(3, 3).T @ par[n][18:] for n in names])
    x = centres - centres.mean(0)
    _, _, vt = np.linalg.svd(x)
    angle = np.degrees(np.arctan2(x @ vt[1], x @ vt[0]))
    order = [names[i] for i in np.argsort(angle)]
    order.remove("templeR0001.png")  # the same camera as templeR0030.png (a second exposure)
    gaps = np.diff([angle[names.index(n)] for n in order] + [angle[names.index(order[0])] + 360.0])
    start = int(np.argmax(gaps)) + 1  # begin after the largest gap
    order = order[start:] + order[:start]
    r0, r1, c0, c1 = CROP
    cameras = []
    for k, name in enumerate(order):
        v = par[name]
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:]
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        img = np.asarray(Image.open(src_dir / name).convert("L"))  # (480, 640) landscape
        flipped = R[0] @ vt[2] > 0  # latitude +82: turned 180 degrees against the others
        if not flipped:
            img = np.rot90(img, 1)
            Rn, tn = np.stack([R[1], -R[0], R[2]]), np.array([t[1], -t[0], t[2]])
            intr = (fy, fx, cy, 639 - cx)
        else:
            img = np.rot90(img, 3)
            Rn, tn = np.stack([-R[1], R[0], R[2]]), np.array([-t[1], t[0], t[2]])
            intr = (fy, fx, 479 - cy, cx)
        img = np.ascontiguousarray(img[r0:r1, c0:c1])
        Image.fromarray(img).save(out / f"temple_{k:02d}.png", optimize=True)
        cameras.append(
            {
                "frame": k,
                "file": f"temple_{k:02d}.png",
                "source": name,
                "fx": intr[0],
                "fy": intr[1],
                "cx": intr[2] - c0,
                "cy": intr[3] - r0,
                "R": Rn.tolist(),
                "t": tn.tolist(),
            }
        )
    meta = {
        "description": "Middlebury templeRing (Seitz et al. 2006), 46 views in ring order, upright, cropped",
        "convention": "x_cam = R X + t (rows of R: camera axes u right, v down, viewing direction, in world "
        "coordinates); pixel = (fx x/z + cx, fy y/z + cy), 0-based pixel centres",
        "image_size": [c1 - c0, r1 - r0],
        "bounding_box": [[-0.023121, -0.038009, -0.091940], [0.078626, 0.121636, -0.017395]],
        "cameras": cameras,
    }
    (out / "cameras.json").write_text(json.dumps(meta, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1])
