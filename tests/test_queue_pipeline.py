"""The service's processing of one job (service.pipeline.Pipeline), in-process on a simulated stack."""

from __future__ import annotations

import json

import numpy as np
import plyfile
import pytest
import tifffile

from api_schemas import ProcessingOptions
from drivers.config import CalibrationConfig
from drivers.sim import MicroscopeOptics, render_focus_stack, surfaces
from service.files import sha256_of
from service.pipeline import Pipeline


@pytest.fixture(scope="module")
def stack():
    optics = MicroscopeOptics()
    step = surfaces.step((96, 128), optics.px_um, height_um=20.0, texture_seed=2)
    return render_focus_stack(step, np.arange(-10.0, 32.0, 2.0), optics=optics, seed=4)


def test_results_are_calibrated_listed_with_checksums_and_complete(stack, tmp_path):
    calibration = CalibrationConfig(version="step standard 2026-11", z_scale=1.02, z_offset_um=1.5)
    options = ProcessingOptions(step_height={"reference": {"x": 4, "y": 4, "width": 40, "height": 88},
                                             "measure": {"x": 84, "y": 4, "width": 40, "height": 88}})
    pipeline = Pipeline(["sff", "eff"], options, stack.px_um, tmp_path, {"job": "j_test"}, calibration)
    for image, z in zip(stack.stack, stack.z_um):
        pipeline.add(image, float(z))
    warnings: list[str] = []
    records = pipeline.finish("j_test", warnings.append)

    assert warnings == []
    assert sorted(r.name for r in records) == ["all_in_focus.png", "confidence.tiff", "depth.png", "depth.tiff",
                                               "depth.x3p", "edges.ply", "points.ply", "rejection.tiff",
                                               "report.json", "uncertainty.tiff"]
    # Nothing else in the results directory: no temporary file left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(r.name for r in records)
    for record in records:
        path = tmp_path / record.name
        assert record.size_bytes == path.stat().st_size and record.sha256 == sha256_of(path)

    depth = tifffile.imread(tmp_path / "depth.tiff")
    valid = np.isfinite(depth)
    expected = 1.02 * stack.height_um + 1.5
    interior = np.ones_like(valid)
    interior[:, 54:74] = False
    assert valid[interior].mean() > 0.9
    assert np.sqrt(np.mean((depth - expected)[valid & interior] ** 2)) < 0.5
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["calibration"]["version"] == "step standard 2026-11"
    assert report["step_height"]["step_height_um"] == pytest.approx(1.02 * 20.0, rel=0.02)
    assert report["eff"]["edge_points"] > 50
    edges = plyfile.PlyData.read(str(tmp_path / "edges.ply"))["vertex"]
    assert len(edges) == report["eff"]["edge_points"]
    assert {"x", "y", "z", "intensity"} <= {p.name for p in edges.properties}
    # Both clouds in one frame: at the same x, y they hold the same point. The step is symmetric in y, so heights
    # cannot tell a mirrored frame; the texture can: an edge point's intensity (the stack's mean) follows the dense
    # cloud's (all-in-focus) at the same x, y, and would not at the mirrored row.
    dense = plyfile.PlyData.read(str(tmp_path / "points.ply"))["vertex"]
    at = {(round(float(x), 3), round(float(y), 3)): (float(z), float(i))
          for x, y, z, i in zip(dense["x"], dense["y"], dense["z"], dense["intensity"])}
    pairs = [(*at[key], float(z), float(i)) for key, z, i in
             (((round(float(x), 3), round(float(y), 3)), z, i)
              for x, y, z, i in zip(edges["x"], edges["y"], edges["z"], edges["intensity"])) if key in at]
    assert len(pairs) > 0.5 * len(edges)
    dense_z, dense_i, edge_z, edge_i = np.transpose(pairs)
    assert np.median(np.abs(dense_z - edge_z)) < 1.0  # the same point's height: within half a 2 um Z step
    assert np.corrcoef(dense_i, edge_i)[0, 1] > 0.5  # measured 0.93; 0.03 with the mirrored edges.ply of before


def test_uncalibrated_heights_and_a_region_outside_the_map(stack, tmp_path):
    options = ProcessingOptions(step_height={"reference": {"x": 0, "y": 0, "width": 10, "height": 10},
                                             "measure": {"x": 120, "y": 0, "width": 20, "height": 10}})
    pipeline = Pipeline(["sff"], options, stack.px_um, tmp_path, {})
    for image, z in zip(stack.stack, stack.z_um):
        pipeline.add(image, float(z))
    with pytest.raises(ValueError, match=r"processing.step_height.measure: region .* extends beyond the 128x96"):
        pipeline.finish("j_test", lambda message: None)


def test_bad_processing_options_are_refused_by_processing(tmp_path):
    with pytest.raises(ValueError, match="window"):
        Pipeline(["sff"], ProcessingOptions(focus_measure="glv", window_px=1), 0.69, tmp_path, {})


def test_unset_options_take_processings_defaults_and_the_api_quotes_them(stack, tmp_path):
    # One source: an empty ProcessingOptions runs with processing.sff.DEFAULTS (as report.json records them), and
    # the API's descriptions quote the defaults from processing rather than from a copy that could drift.
    from inspect import signature

    from processing.eff import edge_from_focus
    from processing.sff import DEFAULTS

    pipeline = Pipeline(["sff"], ProcessingOptions(), stack.px_um, tmp_path, {"job": "j_test"})
    for image, z in zip(stack.stack, stack.z_um):
        pipeline.add(image, float(z))
    pipeline.finish("j_test", lambda message: None)
    used = json.loads((tmp_path / "report.json").read_text())["sff"]["options"]
    assert {k: used[k] for k in ("measure", "window", "refine", "aggregation")} == \
        {k: DEFAULTS[k] for k in ("measure", "window", "refine", "aggregation")}
    fields = ProcessingOptions.model_fields
    assert f"({DEFAULTS['afva_epochs']})" in fields["afva_epochs"].description
    assert f"({signature(edge_from_focus).parameters['upper'].default:g})" in fields["eff_upper"].description
