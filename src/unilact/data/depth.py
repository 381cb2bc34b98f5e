"""Depth normalisation to [0, 1] (docs/data.md) and the 16-bit code the cache stores it in.

`clip` (default for metric depth): clip metres to [near, far], then map linearly to [0, 1], so
one value means one distance in every frame. `minmax` (what the official code does, and the only
sensible choice for relative depth such as Depth-Anything's): per frame, the valid pixels' min
maps to 0 and max to 1. Invalid pixels (0, NaN, inf) are excluded from min/max and filled with
`invalid_fill` (1.0 = "far away", right for the simulator's empty background).
"""

from __future__ import annotations

import warnings

import numpy as np

NORMALISATIONS = ("clip", "minmax")
_SCALE = 65534  # stored code: 0 = invalid, 1..65535 = value in [0, 1]


def resolve_mode(mode: str, metric: bool) -> str:
    """`data.depth_norm` for one dataset: `auto` is clip for metric depth, minmax for relative depth."""
    return ("clip" if metric else "minmax") if mode == "auto" else mode


def valid_mask(depth: np.ndarray) -> np.ndarray:
    return np.isfinite(depth) & (depth > 0)


def normalise(depth: np.ndarray, mode: str, near: float, far: float, invalid_fill: float = 1.0) -> np.ndarray:
    """(..., H, W) metres (or relative depth) -> float32 in [0, 1]; invalid pixels = invalid_fill."""
    return decode(encode(depth, mode, near, far), invalid_fill)


def encode(depth: np.ndarray, mode: str, near: float, far: float) -> np.ndarray:
    """(T, H, W) float depth -> (T, H, W) uint16 code of the normalised value; 0 marks invalid."""
    if mode not in NORMALISATIONS:
        raise ValueError(f"depth normalisation {mode!r} is not one of {NORMALISATIONS}")
    depth = np.asarray(depth, np.float32)
    valid = valid_mask(depth)
    d = np.where(valid, depth, np.nan)
    if mode == "clip":
        unit = (np.clip(d, near, far) - near) / (far - near)
    else:
        flat = d.reshape(len(d), -1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-invalid frames end up all code 0
            lo = np.nanmin(flat, axis=1)[:, None, None]
            hi = np.nanmax(flat, axis=1)[:, None, None]
        span = np.where(hi > lo, hi - lo, 1.0)
        unit = (d - lo) / span
    code = 1 + np.round(np.nan_to_num(unit, nan=0.0) * _SCALE)
    return np.where(valid, code, 0).astype(np.uint16)


def decode(code: np.ndarray, invalid_fill: float = 1.0) -> np.ndarray:
    """uint16 code -> float32 in [0, 1], invalid pixels set to invalid_fill."""
    unit = (code.astype(np.float32) - 1) / np.float32(_SCALE)
    return np.where(code == 0, np.float32(invalid_fill), unit).astype(np.float32)
