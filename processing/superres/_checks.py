"""Validation of a burst at the door of every public function."""

from __future__ import annotations

import numpy as np

MIN_SIDE_PX = 16


def check_burst(frames, *, min_frames: int = 2, name: str = "frames") -> np.ndarray:
    """(K, H, W) float32 copy of a burst, after checking count, shapes, dtypes and values.

    Raises
    ------
    ValueError
        Naming ``name`` and the offending frame: fewer than ``min_frames`` frames, frames of different shapes or
        dtypes, not 2-D, smaller than 16 px, not real numbers, or not finite.
    """
    if isinstance(frames, np.ndarray):
        if frames.ndim == 2:
            frames = frames[None]
        if frames.ndim != 3:
            raise ValueError(f"{name} must be a (K, H, W) array or a sequence of 2-D frames, got shape {frames.shape}")
        items = list(frames)
        dtypes = {frames.dtype}
    else:
        try:
            items = [np.asarray(f) for f in frames]
        except TypeError as exc:
            raise ValueError(f"{name} must be a sequence of 2-D frames, got {type(frames).__name__}") from exc
        dtypes = {f.dtype for f in items}
    if len(items) < min_frames:
        raise ValueError(f"{name} must hold at least {min_frames} frame(s), got {len(items)}")
    if len(dtypes) > 1:
        raise ValueError(f"{name} mixes dtypes {sorted(str(d) for d in dtypes)}; a burst has one pixel format")
    dtype = dtypes.pop()
    if not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)) or dtype == np.bool_:
        raise ValueError(f"{name} must hold integer or floating-point pixels, got dtype {dtype}")
    shape0 = items[0].shape
    for k, f in enumerate(items):
        if f.ndim != 2:
            raise ValueError(f"{name}[{k}] must be a 2-D grayscale frame, got shape {f.shape}")
        if f.shape != shape0:
            raise ValueError(f"{name}[{k}] has shape {f.shape}, {name}[0] has {shape0}; all frames must match")
    if min(shape0) < MIN_SIDE_PX:
        raise ValueError(f"{name} frames must be at least {MIN_SIDE_PX}x{MIN_SIDE_PX} px, got {shape0}")
    stack = np.stack(items).astype(np.float32)
    if not np.all(np.isfinite(stack)):
        bad = int(np.flatnonzero(~np.isfinite(stack).reshape(len(items), -1).all(axis=1))[0])
        raise ValueError(f"{name}[{bad}] holds NaN or infinite pixels")
    return stack


def check_scale(scale) -> int:
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or not 2 <= scale <= 8:
        raise ValueError(f"scale must be an integer from 2 to 8, got {scale!r}")
    return int(scale)


def check_shifts(shifts_px, n_frames: int) -> np.ndarray:
    shifts = np.asarray(shifts_px, dtype=np.float64)
    if shifts.shape != (n_frames, 2):
        raise ValueError(f"shifts_px must have shape ({n_frames}, 2) (dx, dy per frame), got {shifts.shape}")
    if not np.all(np.isfinite(shifts)):
        raise ValueError("shifts_px holds NaN or infinite values")
    return shifts


def resolve_device(device):
    """``torch.device`` of ``device``; default CUDA when available, else CPU."""
    import torch

    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
