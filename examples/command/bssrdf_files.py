"""Read and write the files that bssrdf's `command` node exchanges with a program.

The formats are in docs/command.md: images, maps, normals, surfaces and irradiance as
OpenEXR, masks as 8-bit PNG, everything else as JSON. Needs numpy, OpenEXR and Pillow
(`pip install numpy OpenEXR Pillow`). Arrays are row-major with row 0 at the top.
"""

import json

import numpy as np
import OpenEXR
from PIL import Image


def read_exr(path):
    """All channels of an OpenEXR file as float32 arrays by name, and its header."""
    with OpenEXR.File(path, separate_channels=True) as f:
        channels = {name: np.asarray(c.pixels, dtype=np.float32) for name, c in f.channels().items()}
        return channels, dict(f.header())


def write_exr(path, channels, **attributes):
    """Write float32 channels (name -> 2-D array) and header attributes (numbers, strings)."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attributes)
    arrays = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in channels.items()}
    with OpenEXR.File(header, arrays) as f:
        f.write(path)


def read_mask(path):
    """A mask PNG as a boolean array: True on the object."""
    return np.asarray(Image.open(path).convert("L")) > 127


def write_mask(path, mask):
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8), mode="L").save(path)


def read_image(path):
    """An image EXR as an H x W x 3 float32 array of linear RGB."""
    c, _ = read_exr(path)
    return np.stack([c["R"], c["G"], c["B"]], axis=-1)


def write_image(path, rgb):
    write_exr(path, {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]})


def read_scalar_map(path):
    c, _ = read_exr(path)
    return c["Y"]


def write_scalar_map(path, values):
    write_exr(path, {"Y": values})


def write_surface(path, mask, front_depth, pixel_size, distance_unit, front_normals=None, back_depth=None,
                  back_normals=None):
    """A surface: depths in `distance_unit` ("mm" or "object_width"), pixel_size in the same
    unit. Normals (H x W x 3) may be left out (bssrdf derives them from the depth) and so may
    the back (the front mirrored through z = 0)."""
    channels = {"mask": mask.astype(np.float32), "front.Z": front_depth}
    for prefix, normals in (("front", front_normals), ("back", back_normals)):
        if normals is not None:
            for k, axis in enumerate("XYZ"):
                channels[f"{prefix}.N.{axis}"] = normals[..., k]
    if back_depth is not None:
        channels["back.Z"] = back_depth
    write_exr(path, channels, pixel_size=float(pixel_size), distance_unit=distance_unit)


def read_surface(path):
    """A surface as a dict: mask, front_depth, back_depth, front_normals, back_normals (when
    present), pixel_size, distance_unit."""
    c, header = read_exr(path)
    out = {"mask": c["mask"] > 0.5, "front_depth": c["front.Z"], "pixel_size": float(header["pixel_size"]),
           "distance_unit": header["distance_unit"]}
    if "back.Z" in c:
        out["back_depth"] = c["back.Z"]
    for prefix in ("front", "back"):
        if f"{prefix}.N.X" in c:
            out[f"{prefix}_normals"] = np.stack([c[f"{prefix}.N.{a}"] for a in "XYZ"], axis=-1)
    return out


def read_json(path):
    with open(path) as f:
        return json.load(f)


def write_json(path, value):
    with open(path, "w") as f:
        json.dump(value, f)
