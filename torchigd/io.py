"""Images people look at: EXR (linear, exact), PNG (tone-mapped sRGB), and
the signed colour map of gradient images (grey 0, pink +, dark blue -)."""
from __future__ import annotations

import math
import os

import numpy as np
import torch

from . import _checks


def _image_array(image, name="image") -> np.ndarray:
    """(H, W, C) with C in 1, 3, 4 from (H, W) or (H, W, C); finite values only where asked by the caller."""
    arr = _checks.to_numpy(image, name)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3, 4):
        raise ValueError(f"{name}: expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {tuple(arr.shape)}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name}: the image is empty, shape {tuple(arr.shape)}")
    return arr


def _parent(path):
    path = os.fspath(path)
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    if os.path.isdir(path):
        raise ValueError(f"path: {path!r} is a directory")
    return path


def write_exr(path, image) -> None:
    """Writes a float image as a float32 OpenEXR file (no tone mapping): (H, W) and (H, W, 1) as
    channel Y, (H, W, 3) as R, G, B, (H, W, 4) as R, G, B, A. ``read_exr`` gives back the same
    shape and values (bit-exact in float32)."""
    import OpenEXR

    arr = _image_array(image).astype(np.float32)
    gray = _checks.to_numpy(image, "image").ndim == 2
    if arr.shape[2] == 1:
        channels = {"Y": np.ascontiguousarray(arr[..., 0])}
    else:
        channels = {"RGB": np.ascontiguousarray(arr[..., :3])}
        if arr.shape[2] == 4:
            channels["A"] = np.ascontiguousarray(arr[..., 3])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "torchigd_shape": "HW" if gray else "HWC"}
    with OpenEXR.File(header, channels) as f:
        f.write(_parent(path))


def read_exr(path) -> torch.Tensor:
    """Reads an OpenEXR file as a float32 tensor: (H, W, 3) for RGB, (H, W, 4) for RGBA (however
    the file stores them: R, G, B[, A] channels or OpenEXR's merged RGB/RGBA arrays), (H, W) for a
    single channel (Y, or any one named channel) written as (H, W), (H, W, 1) when written so."""
    import OpenEXR

    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"path: {path!r} is a directory, not an EXR file")
    if not os.path.isfile(path):
        raise ValueError(f"path: no such file: {path!r}")
    try:
        with OpenEXR.File(path) as f:
            ch = {k: np.asarray(v.pixels, dtype=np.float32) for k, v in f.channels().items()}
            header = dict(f.header())
    except Exception as exc:
        raise ValueError(f"path: {path!r} is not a readable OpenEXR file ({exc})") from exc
    if "RGBA" in ch:
        arr = ch["RGBA"]
    elif "RGB" in ch:
        arr = ch["RGB"]
        if "A" in ch:
            arr = np.concatenate([arr, ch["A"][..., None]], axis=2)
    elif all(c in ch for c in ("R", "G", "B")):
        arr = np.stack([ch[c] for c in ("R", "G", "B")] + ([ch["A"]] if "A" in ch else []), axis=2)
    elif len(ch) == 1:
        arr = next(iter(ch.values()))
        if arr.ndim == 2 and header.get("torchigd_shape") != "HW":
            arr = arr[..., None]
    else:
        raise ValueError(f"path: {path!r} has no RGB(A) channels and more than one other ({sorted(ch)})")
    return torch.from_numpy(np.ascontiguousarray(arr))


def _exposure(exposure) -> float:
    exposure = _checks.real_number(exposure, "exposure")
    if not (math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure: expected a positive finite number, got {exposure}")
    return exposure


def to_srgb8(image, exposure: float = 1.0) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB (clipped at 1 after exposure). NaN or Inf raise (they have no colour)."""
    exposure = _exposure(exposure)
    arr = _image_array(image).astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"image: contains {int((~np.isfinite(arr)).sum())} NaN or Inf values")
    arr = np.clip(arr * exposure, 0.0, 1.0)
    srgb = np.where(arr <= 0.0031308, 12.92 * arr, 1.055 * np.power(arr, 1 / 2.4) - 0.055)
    out = np.round(srgb * 255).astype(np.uint8)
    return np.repeat(out, 3, axis=2) if out.shape[2] == 1 else out[..., :3]


def write_png(path, image, exposure: float = 1.0) -> None:
    """Writes a linear image as a tone-mapped (exposure, clip, sRGB) 8-bit PNG."""
    from PIL import Image

    Image.fromarray(to_srgb8(image, exposure)).save(_parent(path))


# Anchors of the signed map: dark blue (-1), grey (0), pink (+1), as in the
# seed note's gradient figures.
_NEG = np.array([0.05, 0.10, 0.45])
_ZERO = np.array([0.5, 0.5, 0.5])
_POS = np.array([1.0, 0.45, 0.75])


def signed_colormap(values, scale: float | None = None) -> np.ndarray:
    """Maps a signed (H, W) or (H, W, 3) image (channels averaged) to RGB in
    [0, 1]: grey for 0, pink for +scale, dark blue for -scale.
    ``scale`` defaults to the 99th percentile of |values|."""
    v = _checks.to_numpy(values, "values").astype(np.float64)
    if v.ndim == 3:
        v = v.mean(axis=2)
    if v.ndim != 2:
        raise ValueError(f"values: expected (H, W) or (H, W, C), got {tuple(v.shape)}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"values: contains {int((~np.isfinite(v)).sum())} NaN or Inf values")
    if scale is None:
        scale = float(np.percentile(np.abs(v), 99)) or 1.0
    else:
        scale = _checks.real_number(scale, "scale")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale: expected a positive number, got {scale}")
    x = np.clip(v / scale, -1, 1)[..., None]
    return np.where(x >= 0, _ZERO + x * (_POS - _ZERO), _ZERO - x * (_NEG - _ZERO))


def write_signed_png(path, values, scale: float | None = None) -> None:
    """Writes a gradient image through signed_colormap as an 8-bit PNG (no gamma: colours are the map's)."""
    from PIL import Image

    rgb = signed_colormap(values, scale)
    Image.fromarray(np.round(rgb * 255).astype(np.uint8)).save(_parent(path))
