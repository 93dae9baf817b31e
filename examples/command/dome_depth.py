"""A depth estimator for bssrdf's `command` node: the silhouette's distance transform raised
to a dome, z = sqrt(d (2 R - d)) with d the distance to the background and R its largest
value, so a disc becomes the hemisphere. Scaled by `--dome` (1: as deep as the object is
narrow). Distances are in object widths, as the single-image graph's depth estimators give.

    python3 dome_depth.py MATTE.png SURFACE.exr [--dome 1.0]
"""

import argparse
import sys

import numpy as np


def distance_to_background(mask):
    """Euclidean distance (pixels) from each object pixel's centre to the nearest background
    pixel's centre, by brute force over the object's boundary, in chunks."""
    padded = np.pad(mask, 1, constant_values=False)
    inner = padded[1:-1, 1:-1]
    edge = ~inner & (padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:])
    by, bx = np.nonzero(edge)
    if by.size == 0:  # the object fills the frame: its border is the background
        h, w = mask.shape
        by = np.concatenate([np.full(w, -1), np.full(w, h), np.arange(h), np.arange(h)])
        bx = np.concatenate([np.arange(w), np.arange(w), np.full(h, -1), np.full(h, w)])
    oy, ox = np.nonzero(mask)
    d = np.empty(oy.size)
    for start in range(0, oy.size, 4096):
        sy, sx = oy[start:start + 4096, None], ox[start:start + 4096, None]
        d[start:start + 4096] = np.sqrt(((sy - by[None]) ** 2 + (sx - bx[None]) ** 2).min(axis=1))
    out = np.zeros(mask.shape)
    out[oy, ox] = d
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("matte")
    parser.add_argument("surface")
    parser.add_argument("--dome", type=float, default=1.0)
    args = parser.parse_args()
    # Here, not at the top: the in-process example imports this file's distance transform only.
    from bssrdf_files import read_mask, write_surface

    mask = read_mask(args.matte)
    if not mask.any():
        sys.exit(f"{args.matte}: the matte is empty")
    rows, cols = np.nonzero(mask)
    width_px = max(rows.max() - rows.min() + 1, cols.max() - cols.min() + 1)
    d = distance_to_background(mask)
    radius = d.max()
    z_px = np.sqrt(np.clip(d * (2 * radius - d), 0, None)) * args.dome
    write_surface(args.surface, mask, (z_px / width_px).astype(np.float32), 1.0 / width_px, "object_width")
    print(f"dome over {mask.sum()} pixels, {width_px} px wide, {radius:.1f} px deep before scaling")


if __name__ == "__main__":
    main()
