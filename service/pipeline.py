"""From slices to result files: the processing of one job, fed one slice at a time.

:class:`Pipeline` wraps :class:`processing.sff.FocusAccumulator` (which also serves edge from focus), so a Z-sweep
is processed while the stage moves and only the last steps (interpolation, refinement, export) remain after the
last frame. Each result file's size and SHA-256 are recorded for the results listing; :mod:`processing.export`
writes every file to a temporary name and renames it, so a crash never leaves a half file under a final name.
"""

from __future__ import annotations

import mimetypes
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import TypeAdapter

from api_schemas import ProcessingOptions, Region
from drivers.config import CalibrationConfig
from drivers.errors import DeviceError
from drivers.instrument import Instrument
from processing import export
from processing.eff import EdgeResult, edge_from_focus
from processing.evaluation import features
from processing.evaluation.regions import rectangle_mask
from processing.sff import REJECTION_CODES, FocusAccumulator, FocusResult, rejection_counts
from processing.summary import depth_summary
from processing.x3p import X3pMetadata, write_x3p
from service.files import sha256_of, write_json
from service.store import JobRecord, ResultRecord, utc
from service.versions import versions

# API option name -> processing option name; unset API options are not passed, so processing's defaults apply.
_SFF_OPTIONS = {"focus_measure": "measure", "window_px": "window", "interpolation": "interpolation",
                "refine": "refine", "min_confidence": "min_confidence", "max_uncertainty_um": "max_uncertainty_um",
                "aggregation": "aggregation", "afva_epochs": "afva_epochs", "afva_seed": "afva_seed"}
_EFF_OPTIONS = {"eff_upper": "upper", "eff_lower": "lower", "max_uncertainty_um": "max_uncertainty_um"}
ProgressCallback = Callable[[float, float], None]
"""``progress(fraction, eta_s)`` of a long processing step (AFVA training); raising in it stops the step."""
_MEDIA_TYPES = {".tiff": "image/tiff", ".png": "image/png", ".ply": "application/x-ply", ".json": "application/json",
                ".x3p": "application/x-x3p"}  # X3P (ISO 25178-72) has no registered media type


@dataclass(frozen=True)
class HeightMap:
    """A job's dense height map as evaluation takes it: µm, NaN where invalid, ``px_um`` apart, with the per-point
    1-sigma height uncertainty, µm, where the method gives one."""

    depth_um: np.ndarray
    px_um: float
    uncertainty_um: np.ndarray | None = None


def _options(options: ProcessingOptions, names: dict[str, str]) -> dict:
    return {name: getattr(options, field) for field, name in names.items() if getattr(options, field) is not None}


def sff_options(options: ProcessingOptions) -> dict:
    """The set shape-from-focus options, under :func:`processing.sff.shape_from_focus`'s names."""
    return _options(options, _SFF_OPTIONS)


_ISO_TIME = TypeAdapter(datetime)


def run_info(job: JobRecord, px_um: float, instrument: Instrument) -> dict:
    """Everything needed to reproduce a job: its settings, the instrument configuration, software versions."""
    identity: dict[str, str] = {}
    for name in ("stage", "light"):
        try:
            identity[name] = getattr(instrument, name).identify()
        except DeviceError as exc:
            identity[name] = f"unavailable: {exc}"
    try:
        info = instrument.camera.info()
        identity["camera"] = f"{info.vendor} {info.model} {info.serial}"
    except DeviceError as exc:
        identity["camera"] = f"unavailable: {exc}"
    return {
        # ISO 8601 UTC exactly as the API writes a job's created_at (pydantic's datetime), not the stored epoch.
        "job": job.id, "kind": job.kind, "created_at": _ISO_TIME.dump_python(utc(job.created_at), mode="json"),
        "spec": job.spec, "px_um": px_um,
        "instrument": {"name": instrument.config.name, "simulated": instrument.simulator is not None,
                       "identity": identity, "config": instrument.config.model_dump(mode="json")},
        "software": versions(),
    }


@dataclass(frozen=True)
class FocusOutputs:
    """A stack's processing before any file is written (picklable: a Dask worker returns it to the service).

    ``timings_s``: ``first_to_last_slice``, ``processing_during_acquisition`` and ``finish`` (the last steps),
    seconds; ``first_slice_at`` is the wall-clock time (epoch s) of the first slice, comparable across processes.
    """

    z_um: np.ndarray
    dense: FocusResult | None
    edges: EdgeResult | None
    timings_s: dict[str, float]
    first_slice_at: float


class Focus:
    """The computing part of a job's processing: slices in, :class:`FocusOutputs` out; writes nothing, so the
    same object runs in the service or on a cluster's worker (:mod:`service.executor`).

    ``calibration`` is applied to the stage positions (``z_scale * z + z_offset_um``), so every height result is
    calibrated; ``None`` for heights given by the client (an uploaded stack). Raises ``ValueError`` for options
    that processing refuses.
    """

    def __init__(self, outputs: list[str], options: ProcessingOptions,
                 calibration: CalibrationConfig | None = None) -> None:
        self.outputs = list(outputs)
        self.options = options
        self.calibration = calibration
        self._accumulator = FocusAccumulator(edges="eff" in self.outputs, **sff_options(options))
        self._processing_s = 0.0
        self._first_slice_at: float | None = None
        self._first_slice_wall = 0.0
        self._last_slice_at = 0.0

    def add(self, image: np.ndarray, z_um: float) -> None:
        started = time.perf_counter()
        if self._first_slice_at is None:
            self._first_slice_at = started
            self._first_slice_wall = time.time()
        self._last_slice_at = started
        if self.calibration is not None:
            z_um = self.calibration.z_scale * z_um + self.calibration.z_offset_um
        self._accumulator.add(image, z_um)
        self._processing_s += time.perf_counter() - started

    def result(self, progress: ProgressCallback | None = None) -> FocusOutputs:
        """The dense result (with ``sff``) and the edges (with ``eff``); ``progress`` as in
        :meth:`Pipeline.finish`."""
        started = time.perf_counter()
        dense = self._accumulator.result(progress) if "sff" in self.outputs else None
        edges = edge_from_focus(self._accumulator, **_options(self.options, _EFF_OPTIONS)) \
            if "eff" in self.outputs else None
        first = self._first_slice_at or started
        timings = {"first_to_last_slice": self._last_slice_at - first,
                   "processing_during_acquisition": self._processing_s,
                   "finish": time.perf_counter() - started}
        return FocusOutputs(self._accumulator.z_um, dense, edges, timings, self._first_slice_wall or time.time())


class Pipeline:
    """Processing of one job: :class:`Focus` fed one slice at a time, then the result files.

    Parameters
    ----------
    outputs
        ``"sff"`` (dense depth) and/or ``"eff"`` (edge depth).
    options
        The job's processing options.
    px_um
        Lateral pixel size, µm, for the point clouds.
    results_dir
        Where the result files go.
    info
        The job's :func:`run_info`, copied into ``report.json``.
    calibration
        The instrument's height calibration, applied to the stage positions (``z_scale * z + z_offset_um``), so
        every height result is calibrated; ``None`` for heights given by the client (an uploaded stack).
    """

    def __init__(self, outputs: list[str], options: ProcessingOptions, px_um: float, results_dir: Path,
                 info: dict, calibration: CalibrationConfig | None = None) -> None:
        self.focus = Focus(outputs, options, calibration)
        self.calibration = calibration
        self.outputs = list(outputs)
        self.options = options
        self.px_um = px_um
        self.results_dir = results_dir
        self.info = info
        self.height_map: HeightMap | None = None
        """The dense result once :meth:`finish` or :meth:`write` has run with the ``sff`` output."""

    def add(self, image: np.ndarray, z_um: float) -> None:
        self.focus.add(image, z_um)

    def finish(self, job_id: str, warn: Callable[[str], None],
               progress: ProgressCallback | None = None) -> list[ResultRecord]:
        """Finish processing and write the result files; returns them for the results listing.

        ``progress(fraction, eta_s)`` is called while AFVA trains (:meth:`processing.sff.FocusAccumulator.result`);
        an exception it raises (a cancellation) ends the processing before any result file is written.
        """
        return self.write(self.focus.result(progress), job_id, warn)

    def write(self, outputs: FocusOutputs, job_id: str, warn: Callable[[str], None]) -> list[ResultRecord]:
        """Write the result files of ``outputs`` (this pipeline's :class:`Focus` result, computed here or on a
        worker); returns them for the results listing."""
        started = time.perf_counter()
        z = outputs.z_um
        summary: dict = {"slices": int(z.size), "z_range_um": [float(z.min()), float(z.max())], "px_um": self.px_um,
                         "calibration": None if self.calibration is None else self.calibration.model_dump()}
        written: list[tuple[str, str]] = []
        dense = outputs.dense
        if dense is not None:
            # In the calibrated heights' µm: the accumulator saw calibrated stage positions.
            self.height_map = HeightMap(dense.depth_um, self.px_um, dense.uncertainty_um)
            summary["sff"] = _dense_summary(dense)
            written += self._write_dense(dense)
            if not dense.valid.any():
                warn("no point could be measured (no texture in focus?): depth.png and points.ply were not written")
            if self.options.step_height is not None:
                summary["step_height"] = step_height(dense.depth_um, self.options, warn)
        elif self.options.step_height is not None:
            warn("step_height needs the sff output; it was not computed")
        if outputs.edges is not None:
            summary["eff"], files = self._write_edges(outputs.edges)
            written += files
        timings = outputs.timings_s
        summary["timings_s"] = {
            "first_to_last_slice": round(timings["first_to_last_slice"], 4),
            "processing_during_acquisition": round(timings["processing_during_acquisition"], 4),
            "finish": round(timings["finish"] + time.perf_counter() - started, 4),
            "first_slice_to_results": round(time.time() - outputs.first_slice_at, 4),
        }
        report = {"job": job_id, **summary, "options": self.options.model_dump(mode="json"), "run": self.info}
        write_json(self.results_dir / "report.json", report)
        written.append(("report.json", "Summary numbers, timings, all settings, instrument and software versions."))
        return [self._record(job_id, name, description) for name, description in written]

    def _record(self, job_id: str, name: str, description: str) -> ResultRecord:
        return result_record(self.results_dir, job_id, name, description)

    def _write_dense(self, dense: FocusResult) -> list[tuple[str, str]]:
        return write_height_maps(self.results_dir, dense.depth_um, dense.confidence, dense.all_in_focus, self.px_um,
                                 info=self.info, calibration=self.calibration, uncertainty_um=dense.uncertainty_um,
                                 rejection=dense.rejection)

    def _write_edges(self, edges: EdgeResult) -> tuple[dict, list[tuple[str, str]]]:
        summary = {"edge_points": int(edges.z_um.size), "thresholds": [float(t) for t in edges.thresholds],
                   "median_uncertainty_um": _median(edges.uncertainty_um), "options": dict(edges.options)}
        if edges.z_um.size == 0:
            return summary, []
        self.results_dir.mkdir(parents=True, exist_ok=True)
        # The same right-handed frame as points.ply (export.depth_to_points), so the two clouds overlay.
        points, intensity = export.depth_to_points(edges.depth_um, self.px_um, edges.mean_image)
        export.write_ply(self.results_dir / "edges.ply", points, intensity)
        return summary, [("edges.ply", "Edge points (edge from focus): x, y, z in µm, intensity; binary PLY, "
                                       "the frame of points.ply.")]


def result_record(results_dir: Path, job_id: str, name: str, description: str) -> ResultRecord:
    """The results-listing entry of a written file (size, SHA-256, media type)."""
    path = results_dir / name
    media_type = _MEDIA_TYPES.get(path.suffix) or mimetypes.guess_type(name)[0] or "application/octet-stream"
    return ResultRecord(job_id=job_id, name=name, media_type=media_type, size_bytes=path.stat().st_size,
                        sha256=sha256_of(path), description=description)


def write_height_maps(out: Path, depth_um: np.ndarray, confidence: np.ndarray, all_in_focus: np.ndarray,
                      px_um: float, origin_um: tuple[float, float] = (0.0, 0.0), *, info: dict | None = None,
                      calibration: CalibrationConfig | None = None,
                      uncertainty_um: np.ndarray | None = None,
                      rejection: np.ndarray | None = None) -> list[tuple[str, str]]:
    """depth.tiff, depth.x3p, confidence.tiff, all_in_focus.png, with ``uncertainty_um`` uncertainty.tiff, with
    ``rejection`` (processing.sff.REJECTION_CODES) rejection.tiff and, when any point is valid, depth.png and
    points.ply (pixel (0, 0) at ``origin_um`` = (x, y), y down the rows as in
    depth.x3p; the cloud's own y runs up); returns (name, description) of each file written.

    ``info`` (the job's :func:`run_info`) and ``calibration`` (the height calibration applied, ``None`` for
    heights given by the client) identify the instrument and the calibration in depth.x3p; without ``info`` its
    instrument fields say "not available".
    """
    out.mkdir(parents=True, exist_ok=True)
    export.write_tiff(out / "depth.tiff", depth_um, unit="um", px_um=px_um)
    write_x3p(out / "depth.x3p", depth_um, px_um, metadata=_x3p_metadata(info, calibration), origin_um=origin_um)
    export.write_tiff(out / "confidence.tiff", confidence, px_um=px_um)
    export.write_png(out / "all_in_focus.png", all_in_focus)
    files = [("depth.tiff", "Height map, float32 µm, NaN where invalid; pixel spacing in the resolution tags "
                            "(ImageJ/Fiji read it)."),
             ("depth.x3p", "Height map as ISO 25178-72 X3P (metres, float64, NaN where invalid) with the "
                           "instrument's identification, for surface texture software."),
             ("confidence.tiff", "Confidence of every point, float32 0..1."),
             ("all_in_focus.png", "All-in-focus image.")]
    if uncertainty_um is not None:
        export.write_tiff(out / "uncertainty.tiff", uncertainty_um, unit="um", px_um=px_um)
        files.append(("uncertainty.tiff", "1-sigma height uncertainty of every valid point, float32 µm, NaN where "
                                          "invalid (docs/processing.md); pixel spacing as depth.tiff."))
    if rejection is not None:
        codes = {str(code): {"name": name, "meaning": meaning} for code, (name, meaning) in REJECTION_CODES.items()}
        export.write_tiff(out / "rejection.tiff", rejection, px_um=px_um, info={"codes": codes})
        files.append(("rejection.tiff", "Why each point has no height: uint8 code, 0 where measured; the code table "
                                        "is in the file's ImageJ Info (docs/processing.md)."))
    if np.isfinite(depth_um).any():
        export.write_depth_png(out / "depth.png", depth_um, px_um)
        points, intensity = export.depth_to_points(depth_um, px_um, all_in_focus)
        # origin_um is pixel (0, 0)'s place in the image frame (y down the rows, as depth.x3p stores it); the
        # cloud's y runs up the image (processing.export's right-handed frame), so the y offset is subtracted.
        points[:, 0] += origin_um[0]
        points[:, 1] -= origin_um[1]
        export.write_ply(out / "points.ply", points, intensity)
        files += [("depth.png", "False-colour height map with colour bar (µm) and scale bar."),
                  ("points.ply", "Point cloud of the valid points: x, y, z in µm, intensity; binary PLY.")]
    return files


def _x3p_metadata(info: dict | None, calibration: CalibrationConfig | None) -> X3pMetadata:
    """Record2 of depth.x3p from the job's run info: the head's name as the model, the camera that identifies it
    as the serial, software and device versions, the optics as the probing system."""
    if info is None:
        return X3pMetadata(comment="written without the job's run information")
    instrument = info.get("instrument", {})
    identity = instrument.get("identity", {})
    optics = instrument.get("config", {}).get("optics", {})
    software = info.get("software", {}).get("omm3d", "unknown")
    heights = ("heights as given by the client (uploaded stack)" if calibration is None else
               f"height calibration {calibration.version!r}: z = {calibration.z_scale:g} * stage z + "
               f"{calibration.z_offset_um:g} um")
    probe = (f"focus variation, objective {optics['magnification']:g}x NA {optics['na']:g}, "
             f"{optics['wavelength_um']:g} um light" if optics else "focus variation")
    return X3pMetadata(
        model=instrument.get("name", "omm3d") + (" (simulated)" if instrument.get("simulated") else ""),
        serial=f"camera {identity['camera']}" if "camera" in identity else "not available",
        version=f"omm3d {software}; stage {identity.get('stage', 'unknown')}; light {identity.get('light', 'unknown')}",
        probing_identification=probe,
        comment=f"omm3d job {info.get('job', '?')} ({info.get('kind', '?')}); {heights}; no calibration date is "
                f"recorded, so CalibrationDate repeats Date; points not measured are NaN.")


def _median(values: np.ndarray | None) -> float | None:
    finite = values[np.isfinite(values)] if values is not None else np.empty(0)
    return float(np.median(finite)) if finite.size else None


def _dense_summary(dense: FocusResult) -> dict:
    return {
        **depth_summary(dense.depth_um, dense.confidence),
        "median_uncertainty_um": _median(dense.uncertainty_um),
        "rejection_counts": None if dense.rejection is None else rejection_counts(dense.rejection),
        "outliers_removed": int(dense.outliers.sum()),
        "options": {k: v for k, v in dense.options.items()},
        "aggregation": dense.aggregation or {"method": "box"},
    }


def _region(depth_um: np.ndarray, region: Region, name: str) -> np.ndarray:
    height, width = depth_um.shape
    if region.x + region.width > width or region.y + region.height > height:
        raise ValueError(f"processing.step_height.{name}: region {region.model_dump()} extends beyond the "
                         f"{width}x{height} depth map")
    return rectangle_mask(depth_um.shape, 1.0, x=region.x, y=region.y, width=region.width, height=region.height,
                          unit="px")


def step_height(depth_um: np.ndarray, options: ProcessingOptions, warn: Callable[[str], None]) -> dict | None:
    """The report's step height between the two regions of ``options.step_height``: the two levels fitted
    together with a common tilt (ISO 5436-1 type A, :func:`processing.evaluation.features.step_height`)."""
    spec = options.step_height
    reference = _region(depth_um, spec.reference, "reference")
    measure = _region(depth_um, spec.measure, "measure")
    valid = np.isfinite(depth_um)
    if not (reference & valid).any() or not (measure & valid).any():
        warn("step_height: a region has no valid points; the step height was not computed")
        return None
    # The height is the same in any lateral unit (the tilt terms absorb the scale): pixels spare the px_um.
    try:
        fit = features.step_height(depth_um, 1.0, reference=reference, measure=measure)
    except ValueError as exc:  # too few valid points for the fit, overlapping regions
        warn(f"step_height: {exc}; the step height was not computed")
        return None
    return {"step_height_um": fit.height_um, "uncertainty_um": fit.uncertainty_um,
            "residual_rms_um": fit.residual_rms_um, "reference_valid_points": fit.reference_points,
            "measure_valid_points": fit.measure_points, "method": "ISO 5436-1 type A: both levels fitted with a "
                                                                  "common tilt"}
