"""The processing of the frame jobs: MLA calibration, light-field snapshots, bursts.

Glue only: the algorithms are :mod:`processing.lightfield` and :mod:`processing.superres`. Each function takes the
frames a job acquired and returns what goes into ``report.json`` plus the result files it wrote (name,
description), in the style of :class:`service.pipeline.Pipeline`.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from api_schemas.jobs import BurstSpec, CalibrateMlaSpec, SnapshotSpec
from drivers.config import CalibrationConfig, InstrumentConfig, MlaConfig
from processing import export
from processing.lightfield import LensletGrid, MlaGeometry, calibrate_grid, correct_frame, depth_from_light_field
from processing.superres import register, super_resolve
from service.calibrations import MlaCalibration
from service.executor import Run
from service.pipeline import ProgressCallback, depth_summary, sff_options, step_height, write_height_maps

# Offsets spanning less than this (input px) sample the scene at one phase: fusing adds nothing over one frame.
MIN_USEFUL_SPREAD_PX = 0.1

Files = list[tuple[str, str]]

MLA_REGISTRATION_WARNING = (
    "autostereoscopic burst: the gaps between the elemental images do not move with the part, and registering "
    "whole frames pulls the offsets towards zero (in the simulator a fraction of the true shift of the EI "
    "content), so the reported offsets and the fusion are not reliable on this head yet")


def is_autostereoscopic(config: InstrumentConfig) -> bool:
    return config.optics.kind == "autostereoscopic"


def design_geometry(config: InstrumentConfig, gap_um: float | None) -> MlaGeometry:
    """Disparity -> height optics from the configuration's ``[optics]`` and ``[optics.mla]``, and the gap."""
    mla = config.optics.mla or MlaConfig()
    return MlaGeometry(pitch_um=mla.pitch_um, focal_length_um=mla.focal_length_um,
                       gap_um=gap_um if gap_um is not None else mla.gap_um,
                       pixel_um=config.optics.sensor_pixel_um, magnification=config.optics.magnification)


@contextmanager
def simulated_white_target(world) -> Iterator[None]:
    """A uniform white target under the simulated lens while the block runs (what the operator does on a real
    head), then the part again."""
    from drivers.sim import surfaces

    part = world.surface
    world.place(surfaces.tilted_plane(part.shape, part.px_um, slope_x=0.0, texture="none", mean_albedo=1.0))
    try:
        yield
    finally:
        world.place(part)


def calibrate(frames: np.ndarray, spec: CalibrateMlaSpec, config: InstrumentConfig
              ) -> tuple[LensletGrid, np.ndarray, MlaGeometry]:
    """The white image (mean of ``frames``), its lenslet grid and the geometry to store with it."""
    white = frames.astype(np.float32).mean(axis=0)
    grid = calibrate_grid(white, packing=spec.packing)
    return grid, white, design_geometry(config, spec.gap_um)


def scaled_grid(grid: LensletGrid, scale: int) -> LensletGrid:
    """The grid on an image ``scale`` times finer, with superres's pixel-centre convention (output pixel ``n`` at
    input ``(n + 0.5) / scale - 0.5``, so input ``x`` is output ``scale x + (scale - 1) / 2``)."""
    shift = (scale - 1) / 2.0
    return replace(grid, centers_px=grid.centers_px * scale + shift, basis_px=grid.basis_px * scale,
                   offset_px=grid.offset_px * scale + shift, pitch_px=grid.pitch_px * scale,
                   image_shape=(grid.image_shape[0] * scale, grid.image_shape[1] * scale),
                   measured_px=grid.measured_px * scale + shift, residual_rms_px=grid.residual_rms_px * scale,
                   distortion_px=grid.distortion_px * scale)


def light_field_depth(frame: np.ndarray, grid: LensletGrid, geometry: MlaGeometry, spec: SnapshotSpec | BurstSpec,
                      z_um: float, out: Path, warn: Callable[[str], None], run: Run,
                      progress: ProgressCallback | None = None, *, info: dict | None = None,
                      height_calibration: CalibrationConfig | None = None) -> tuple[dict, Files]:
    """Refocusing + depth of a flat-field-corrected frame; writes the height results into ``out``.

    ``run`` is the job's :func:`service.executor.runner`, which runs the refocusing + depth (a GPU step: torch
    refocuses on CUDA where there is one); ``progress(fraction, eta_s)`` is called during AFVA training, as in
    :meth:`service.pipeline.Pipeline.finish`; ``info`` (the job's run info) and ``height_calibration`` (the stage's height calibration) identify the
    instrument in depth.x3p, as :func:`service.pipeline.write_height_maps` says.
    """
    depth = run(depth_from_light_field, frame, grid, geometry, range_um=spec.range_um, n_planes=spec.n_planes,
                z_um=z_um, cost=spec.cost, gpu=True, progress=progress, **sff_options(spec.processing))
    origin = (float(depth.x_um[0]), float(depth.y_um[0]))
    files = write_height_maps(out, depth.height_um, depth.confidence, depth.all_in_focus, depth.px_um, origin,
                              info=info, calibration=height_calibration)
    summary = {**depth_summary(depth.height_um, depth.confidence), "px_um": depth.px_um, "origin_um": list(origin),
               "planes": {"n": int(len(depth.planes_px)), "disparity_px": [float(depth.planes_px[0]),
                                                                          float(depth.planes_px[-1])]},
               "options": {k: (v if isinstance(v, (str, int, float, bool, type(None))) else str(v))
                           for k, v in depth.options.items()}}
    if not depth.valid.any():
        warn("no point could be measured (no texture in focus?): depth.png and points.ply were not written")
    if spec.processing.step_height is not None:
        summary["step_height"] = step_height(depth.height_um, spec.processing, warn)
    return summary, files


def snapshot(frames: np.ndarray, calibration: MlaCalibration, spec: SnapshotSpec, z_um: float, out: Path,
             warn: Callable[[str], None], run: Run, progress: ProgressCallback | None = None,
             **identity) -> tuple[dict, Files]:
    """Average, flat-field correct with the calibration's white image, refocus and compute depth (through
    ``run``, as :func:`light_field_depth`)."""
    raw = frames.astype(np.float32).mean(axis=0)
    if raw.shape != tuple(calibration.grid.image_shape):
        raise ValueError(f"the frame is {raw.shape[1]}x{raw.shape[0]} px but calibration {calibration.version} was "
                         f"made on {calibration.grid.image_shape[1]}x{calibration.grid.image_shape[0]} px (ROI "
                         "changed?): run a calibrate_mla job")
    summary, files = light_field_depth(correct_frame(raw, white=calibration.white), calibration.grid,
                                       calibration.geometry, spec, z_um, out, warn, run, progress, **identity)
    return {"frames_averaged": int(len(frames)), **summary}, files


def burst(frames: np.ndarray, timestamps_ns: list[int], spec: BurstSpec, calibration: MlaCalibration | None,
          z_um: float, out: Path, warn: Callable[[str], None], run: Run, progress: ProgressCallback | None = None,
          **identity) -> tuple[dict, Files]:
    """Register and super-resolve the burst; with a calibration (autostereoscopic head) also refocus + depth; the
    super-resolution and the depth run through ``run`` (:func:`service.executor.runner`).

    ``identity``: ``info`` and ``height_calibration`` for depth.x3p, as :func:`light_field_depth` takes them.

    The report lists each frame's offset against frame 0 with its exposure-start time (seed 000's jitter analysis,
    Fig. 8).

    Raises ``ValueError`` (``processing.superres.RegistrationError``) when a frame cannot be registered.
    """
    if calibration is not None:
        # The pupil pattern of the EIs does not move with the part; dividing it out leaves the moving content.
        frames = np.stack([correct_frame(f, white=calibration.white) for f in frames])
        warn(MLA_REGISTRATION_WARNING)
    offsets = register(frames, max_shift_px=spec.max_shift_px)
    spread = float(np.ptp(offsets, axis=0).max())
    if spread < MIN_USEFUL_SPREAD_PX:
        warn(f"the frames moved by at most {spread:.3f} px against each other: they sample the part at one phase "
             f"and the fusion adds little over one frame (more vibration, or a longer interval_s)")
    # The MAP and network methods solve in torch (a GPU step); bicubic is one OpenCV resize.
    enhanced = run(super_resolve, frames, spec.scale, spec.method, max_shift_px=spec.max_shift_px,
                   solve_scale=spec.solve_scale, gpu=spec.method != "bicubic")
    out.mkdir(parents=True, exist_ok=True)
    export.write_tiff(out / "enhanced.tiff", enhanced)
    export.write_png(out / "enhanced.png", enhanced)
    files: Files = [("enhanced.tiff", f"Super-resolved frame ({spec.method}, x{spec.scale}), float32, the input's "
                                      "intensity scale."),
                    ("enhanced.png", "Super-resolved frame, 8-bit.")]
    summary: dict = {
        "frames": int(len(frames)), "scale": spec.scale, "method": spec.method,
        "input_shape": [int(v) for v in frames.shape[1:]], "enhanced_shape": [int(v) for v in enhanced.shape],
        "registration": {"reference": 0, "offsets_px": [
                             {"frame": k, "t_s": (timestamps_ns[k] - timestamps_ns[0]) * 1e-9, "dx_px": float(dx),
                              "dy_px": float(dy)} for k, (dx, dy) in enumerate(offsets)],
                         "spread_px": spread,
                         "rms_px": float(np.sqrt(np.mean(np.sum(offsets[1:] ** 2, axis=1))))},
    }
    if calibration is not None:
        geometry = replace(calibration.geometry, pixel_um=calibration.geometry.pixel_um / spec.scale)
        summary["lightfield"], depth_files = light_field_depth(enhanced, scaled_grid(calibration.grid, spec.scale),
                                                               geometry, spec, z_um, out, warn, run, progress,
                                                               **identity)
        files += depth_files
    return summary, files


def calibration_summary(record: dict) -> dict:
    """What a report says about the calibration it used."""
    return {"version": record["version"], "job": record["job"], "created_at": record["created_at"],
            "geometry": record["geometry"]}

