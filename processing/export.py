"""Writing measurement results: TIFF data, false-colour PNG, PLY point clouds.

Conventions: heights in µm, invalid points NaN in rasters and absent from point clouds. Point clouds are in a
right-handed frame as a CAD program expects it, looking down on the part as the camera does: x = column * ``px_um``
to the right, y = (rows - 1 - row) * ``px_um`` upwards in the image (origin at the centre of the bottom-left pixel),
z the height, towards the camera (a raster's row 0 is the image's top row, so y runs against the row index; with y
= row the part would be mirrored). Every file is written to a temporary file beside the target and moved into place with ``os.replace``
after an ``fsync``, so neither a reader nor a crash ever leaves half a file under the final name.
"""

from __future__ import annotations

import json
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import plyfile
import tifffile


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; on success it is fsynced and renamed to ``path``, on failure
    removed.

    The data are flushed to disk before the rename: otherwise a power cut soon after can leave the final name
    pointing at an empty file on file systems that delay allocation. The temporary name keeps the suffix, because
    some writers (OpenCV) choose the format by it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{secrets.token_hex(4)}-{path.name}")
    try:
        yield tmp
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def check_2d(name: str, image: np.ndarray) -> np.ndarray:
    """``image`` as an array if it is 2-D and non-empty, else ``ValueError`` naming ``name``."""
    image = np.asarray(image)
    if image.ndim != 2 or min(image.shape) < 1:
        raise ValueError(f"{name} must be a non-empty 2-D array, got shape {image.shape}")
    return image


def check_px(px_um: float, name: str = "px_um") -> float:
    """A pixel spacing as a float if it is a positive finite number, else ``ValueError`` naming ``name``."""
    if isinstance(px_um, bool) or not (isinstance(px_um, (int, float, np.floating, np.integer))
                                       and np.isfinite(px_um) and px_um > 0):
        raise ValueError(f"{name} must be a positive number, got {px_um!r}")
    return float(px_um)


def write_tiff(path: str | os.PathLike, image: np.ndarray, *, unit: str | None = None,
               px_um: float | None = None, info: dict | None = None) -> Path:
    """Write a 2-D array as a single-page TIFF, keeping its dtype (float32 depth maps keep their NaNs), in the
    ImageJ flavour so that ImageJ/Fiji and tifffile read the pixel spacing and the units.

    Parameters
    ----------
    path
        Target file.
    image : (H, W) ndarray of uint8, uint16, float32 or float64 (float64 is stored as float32)
        Depth in µm (NaN = invalid), confidence, or an all-in-focus image.
    unit
        Unit of the pixel values (e.g. ``"um"`` for a depth map): ImageJ's value unit ``vunit``.
    px_um
        Lateral pixel spacing in µm: XResolution = YResolution = 1 / ``px_um`` pixels per µm with ImageJ's
        ``unit=um``. ResolutionUnit is "none", as ImageJ itself writes it for µm (the TIFF tag knows only inch
        and centimetre; a reader that combined centimetre with ImageJ's unit would be off by 10^4).
    info
        More keys for the ``Info`` JSON below, e.g. what the values of a code map mean.

    The ImageJ description holds ``unit`` and ``vunit``; the ImageJ ``Info`` property (Image > Show Info, and
    ``TiffFile.imagej_metadata["Info"]``) holds JSON ``{"unit", "px_um", "invalid"}`` for readers that do not
    parse ImageJ's keys. ImageJ's ``spacing`` (the distance between the slices of a stack) does not apply to a
    single image and is not written.

    Returns
    -------
    Path of the written file.
    """
    image = check_2d("image", image)
    px_um = None if px_um is None else check_px(px_um)
    if image.dtype == np.float64:
        image = image.astype(np.float32)
    if image.dtype not in (np.uint8, np.uint16, np.float32):
        raise ValueError(f"image dtype must be uint8, uint16, float32 or float64, got {image.dtype}")
    about = {"unit": unit, "px_um": px_um, "invalid": "NaN" if image.dtype.kind == "f" else None, **(info or {})}
    metadata: dict = {"Info": json.dumps(about)}
    if unit is not None:
        metadata["vunit"] = unit
    options: dict = {}
    if px_um is not None:
        metadata["unit"] = "um"
        options = {"resolution": (1.0 / px_um, 1.0 / px_um), "resolutionunit": tifffile.RESUNIT.NONE}
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, image, imagej=True, metadata=metadata, **options)
    return Path(path)


def write_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an intensity image (e.g. all-in-focus) as a grey PNG: uint8/uint16 as they are, floats rounded and
    clipped to 8 bit if their range fits [0, 255], else scaled from their min-max to 16 bit."""
    image = check_2d("image", image)
    if image.dtype.kind == "f":
        finite = image[np.isfinite(image)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
        if lo >= 0.0 and hi <= 255.0:
            image = np.clip(np.rint(np.nan_to_num(image)), 0, 255).astype(np.uint8)
        else:
            scale = 65535.0 / (hi - lo) if hi > lo else 0.0
            image = np.clip(np.rint((np.nan_to_num(image, nan=lo) - lo) * scale), 0, 65535).astype(np.uint16)
    elif image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"image dtype must be uint8, uint16 or float, got {image.dtype}")
    return _write_encoded(path, ".png", image)


def _write_encoded(path: str | os.PathLike, ext: str, image: np.ndarray) -> Path:
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise ValueError(f"cv2 could not encode a {image.shape} {image.dtype} image as {ext}")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return Path(path)


def _nice_length(target: float) -> float:
    """The 1-2-5 series value nearest below ``target`` (> 0)."""
    exp = np.floor(np.log10(target))
    for m in (5.0, 2.0, 1.0):
        if m * 10**exp <= target:
            return m * 10**exp
    return 10**exp


def colour_bar_ticks(vmin_um: float, vmax_um: float) -> list[tuple[float, str]]:
    """Round tick values for a colour bar from ``vmin_um`` to ``vmax_um``, and their labels.

    The ticks are the multiples within the range of the smallest 1-2-5 series step that gives at most seven of
    them (at least two), labelled with just the decimals the step needs (``100 um``, ``100.5 um``), as a plot
    library would place them; not the range's quarters (``101.05 um``).

    Raises
    ------
    ValueError
        If the values are not finite or ``vmin_um >= vmax_um``.
    """
    if not (np.isfinite(vmin_um) and np.isfinite(vmax_um) and vmin_um < vmax_um):
        raise ValueError(f"need finite vmin_um < vmax_um, got {vmin_um} and {vmax_um}")
    span = float(vmax_um) - float(vmin_um)
    exp = int(np.floor(np.log10(span / 6.0)))
    step, decimals = next((m * 10.0**e, max(0, -e)) for e in (exp, exp + 1) for m in (1, 2, 5)
                          if span / (m * 10.0**e) <= 6.0)
    # The 1e-9 (in steps) keeps a range end that is a multiple of the step, up to float rounding, as a tick.
    first, last = int(np.ceil(vmin_um / step - 1e-9)), int(np.floor(vmax_um / step + 1e-9))
    return [(round(k * step, decimals), f"{k * step:.{decimals}f} um") for k in range(first, last + 1)]


def write_depth_png(path: str | os.PathLike, depth_um: np.ndarray, px_um: float, *, vmin_um: float | None = None,
                    vmax_um: float | None = None, colormap: int = cv2.COLORMAP_VIRIDIS) -> Path:
    """False-colour picture of a depth map with a colour bar (heights in µm) and a lateral scale bar.

    Parameters
    ----------
    depth_um : (H, W) float
        Heights in µm; NaN (invalid) is drawn mid-grey.
    px_um
        Lateral pixel size in µm, for the scale bar.
    vmin_um, vmax_um
        Colour range; default the 1st and 99th percentile of the valid heights.
    colormap
        An OpenCV colour map.

    Raises
    ------
    ValueError
        If ``depth_um`` is not 2-D, has no valid point, ``px_um`` is not positive or ``vmin_um >= vmax_um``.
    """
    depth = check_2d("depth_um", depth_um).astype(np.float32)
    px_um = check_px(px_um)
    valid = np.isfinite(depth)
    if not valid.any():
        raise ValueError("depth_um has no valid (finite) point to draw")
    lo = float(np.percentile(depth[valid], 1)) if vmin_um is None else float(vmin_um)
    hi = float(np.percentile(depth[valid], 99)) if vmax_um is None else float(vmax_um)
    if hi == lo and vmin_um is None and vmax_um is None:
        lo, hi = lo - 0.5, hi + 0.5
    if not hi > lo:
        raise ValueError(f"need vmin_um < vmax_um, got {lo} and {hi}")
    h, w = depth.shape
    norm = np.clip((np.nan_to_num(depth, nan=lo) - lo) / (hi - lo), 0.0, 1.0)
    picture = cv2.applyColorMap(np.rint(norm * 255).astype(np.uint8), colormap)
    picture[~valid] = (128, 128, 128)

    # Canvas: the map, a colour bar with labels on the right, a scale bar underneath. Sizes follow the image so
    # a 128 px map and a 2048 px map both stay legible.
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, max(0.35, h / 600.0)
    thick = max(1, int(round(scale * 2)))
    ticks = colour_bar_ticks(lo, hi)
    tw = max(cv2.getTextSize(label, font, scale, thick)[0][0] for _, label in ticks)
    th = cv2.getTextSize(ticks[0][1], font, scale, thick)[0][1]
    bar_w, gap = max(8, w // 30), max(6, w // 60)
    margin = th + 2 * gap
    canvas = np.full((h + 2 * margin, w + 3 * gap + bar_w + tw + gap, 3), 255, np.uint8)
    canvas[margin:margin + h, gap:gap + w] = picture
    ramp = np.linspace(255, 0, h).astype(np.uint8)[:, None].repeat(bar_w, axis=1)
    bx = 2 * gap + w
    canvas[margin:margin + h, bx:bx + bar_w] = cv2.applyColorMap(ramp, colormap)
    for value, label in ticks:
        y = margin + int(round((hi - value) / (hi - lo) * (h - 1)))
        cv2.line(canvas, (bx + bar_w, y), (bx + bar_w + gap // 2, y), (0, 0, 0), 1)
        cv2.putText(canvas, label, (bx + bar_w + gap, y + th // 2), font, scale, (0, 0, 0), thick, cv2.LINE_AA)
    length_um = _nice_length(0.25 * w * px_um)
    length_px = int(round(length_um / px_um))
    y = margin + h + gap
    cv2.line(canvas, (gap, y), (gap + length_px, y), (0, 0, 0), max(2, thick))
    label = f"{length_um:g} um"
    cv2.putText(canvas, label, (gap + length_px + gap, y + th // 2), font, scale, (0, 0, 0), thick, cv2.LINE_AA)
    return _write_encoded(path, ".png", canvas)


def depth_to_points(depth_um: np.ndarray, px_um: float,
                    intensity: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Valid points of a depth map (or of an edge map's ``depth_um``) as an (N, 3) array of x, y, z in µm, in the
    module's right-handed frame: x = column * ``px_um``, y = (H - 1 - row) * ``px_um``, z = height.

    Returns the points (float64, row-major order) and the intensity at them (float32) if ``intensity`` is given.
    """
    depth = check_2d("depth_um", depth_um)
    px_um = check_px(px_um)
    rows, cols = np.nonzero(np.isfinite(depth))
    points = np.column_stack([cols * px_um, (depth.shape[0] - 1 - rows) * px_um,
                              depth[rows, cols].astype(np.float64)])
    if intensity is None:
        return points, None
    intensity = np.asarray(intensity)
    if intensity.shape != depth.shape:
        raise ValueError(f"intensity shape {intensity.shape} differs from depth_um shape {depth.shape}")
    return points, intensity[rows, cols].astype(np.float32)


PLY_COMMENTS = (
    "omm3d point cloud; x y z in micrometres (um)",
    "frame: right-handed, looking down on the part as the camera does; x = column * px_um to the right, "
    "y = (rows - 1 - row) * px_um upwards in the image (origin at the bottom-left pixel centre), z = height "
    "towards the camera",
)
"""The header comments of every PLY file :func:`write_ply` writes: units and axes (a PLY has no field for them)."""
_INTENSITY_COMMENT = ("intensity: the all-in-focus (or mean) grey value at the point; red green blue: the same "
                      "grey, scaled from the intensity range to 0..255")


def write_ply(path: str | os.PathLike, points_um: np.ndarray, intensity: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY point cloud: float32 ``x, y, z`` in µm, and with ``intensity`` a float32
    ``intensity`` property (CloudCompare reads it as a scalar field) plus grey ``red, green, blue`` bytes
    (for MeshLab and Open3D, which show colours) scaled from the intensity range. The header's comments
    (:data:`PLY_COMMENTS`, and one on the columns with ``intensity``) give the units and the axes of
    :func:`depth_to_points`.

    Raises
    ------
    ValueError
        If ``points_um`` is not (N, 3), holds non-finite values, or ``intensity`` is not (N,).
    """
    pts = np.asarray(points_um, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_um must be (N, 3), got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("points_um holds NaN or infinite values; drop invalid points first (depth_to_points)")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if intensity is not None:
        inten = np.asarray(intensity, dtype=np.float32)
        if inten.shape != (pts.shape[0],):
            raise ValueError(f"intensity must be ({pts.shape[0]},), got shape {inten.shape}")
        fields += [("intensity", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(pts.shape[0], dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is not None:
        vertex["intensity"] = inten
        lo, hi = (float(inten.min()), float(inten.max())) if inten.size else (0.0, 0.0)
        grey = np.rint((inten - lo) * (255.0 / (hi - lo))) if hi > lo else np.full(inten.shape, 128.0)
        vertex["red"] = vertex["green"] = vertex["blue"] = grey.astype(np.uint8)
    comments = list(PLY_COMMENTS) + ([_INTENSITY_COMMENT] if intensity is not None else [])
    data = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<",
                           comments=comments)
    with atomic_path(path) as tmp:
        data.write(str(tmp))
    return Path(path)
