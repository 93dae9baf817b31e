"""Run the controlled graph on the bundled example from Python and read the depth map and the
profile as numpy arrays.

    python3 examples/python/run_controlled.py
"""

from pathlib import Path

import numpy as np

import bssrdf

REPO = Path(__file__).resolve().parents[2]

result = bssrdf.run(REPO / "graphs/controlled.ron", outputs=["capture.surface", "scale.profile", "dipole.dipole"])
depth = result["capture.surface"]["front_depth"]
profile = result["scale.profile"]
r = np.array(profile["channels"][0]["r"])
rd = np.array([c["rd"] for c in profile["channels"]])
print(result)
print(f"depth map {depth.shape} {depth.dtype}, {depth.max():.2f} mm at its deepest")
print(f"profile: {rd.shape[1]} samples per channel over {r[-1]:.2f} {profile['distance_unit']}")
print("reduced albedo", np.round(result["dipole.dipole"]["reduced_albedo"], 4))
