"""A depth estimator written as an in-process Python node kind, swapped in for the single-image
graph's `depth`: the silhouette's distance transform raised to a dome, the method of
examples/command/dome_depth.py (which runs as an external command), whose distance transform
it reuses.

    pip install ./python          # once, from the repository, with a Rust toolchain
    python3 examples/python/dome_node.py [OUT]
"""

import sys
from pathlib import Path

import numpy as np

import bssrdf

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "examples/command"))
from dome_depth import distance_to_background  # noqa: E402


@bssrdf.node(kind="dome_depth", inputs={"matte": "mask"}, outputs={"surface": "surface"}, params={"dome": 1.0})
def dome_depth(matte, dome):
    """The silhouette's distance transform raised to a dome, z = sqrt(d (2 R - d)), in object widths."""
    rows, cols = np.nonzero(matte)
    width_px = max(np.ptp(rows) + 1, np.ptp(cols) + 1)
    d = distance_to_background(matte)
    z = np.sqrt(np.clip(d * (2 * d.max() - d), 0, None)) * dome / width_px
    return {"mask": matte, "front_depth": z.astype(np.float32), "pixel_size": 1.0 / width_px,
            "distance_unit": "object_width"}


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else "out-dome-node"
    result = bssrdf.run(REPO / "graphs/single-image.ron", swap={"depth": "dome_depth"}, set={"depth.dome": 1.0},
                        out=out, outputs=["depth.surface", "scale.profile"])
    surface = result["depth.surface"]
    profile = result["scale.profile"]
    print(result)
    print(f"depth {surface['front_depth'].shape}, deepest {surface['front_depth'].max():.3f} object widths")
    print(f"profile: {len(profile['channels'][0]['r'])} samples per channel; outputs in {out}")


if __name__ == "__main__":
    main()
