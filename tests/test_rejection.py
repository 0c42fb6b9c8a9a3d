"""Why a point has no height (issue 17): shape from focus's rejection map, one code per decision, each produced by a
scene built to trigger it; and the service's rejection.tiff with the counts in report.json."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from processing._box import box_mean
from processing.sff import REJECTION, REJECTION_CODES, rejection_counts, shape_from_focus
from tests.test_sff import synthetic_stack

Z = np.arange(0.0, 25.0, 2.0)  # 13 slices, 2 µm apart
SHAPE = (64, 80)
COLS = np.indices(SHAPE)[1]


def codes(result) -> dict[str, int]:
    return {name: n for name, n in rejection_counts(result.rejection).items() if n}


def share(result, name: str, region=np.s_[:, :]) -> float:
    return float(np.mean(result.rejection[region] == REJECTION[name]))


def test_valid_points_and_only_they_have_code_zero_and_the_counts_add_up():
    res = shape_from_focus(synthetic_stack(Z, np.where(COLS < 40, 12.0, -3.0), shape=SHAPE), Z)
    assert res.rejection.dtype == np.uint8 and res.rejection.shape == SHAPE
    assert np.array_equal(res.rejection == 0, res.valid)
    assert set(np.unique(res.rejection)) <= set(REJECTION_CODES)
    counts = rejection_counts(res.rejection)
    assert list(counts) == [name for name, _ in REJECTION_CODES.values()]
    assert sum(counts.values()) == res.rejection.size and counts["valid"] == int(res.valid.sum())


@pytest.mark.parametrize("outside_um", [-3.0, 27.0])
def test_a_surface_just_outside_the_sweep_is_out_of_range(outside_um):
    # the right half 3 µm below the first or above the last slice: its focus rises to the end of the sweep
    res = shape_from_focus(synthetic_stack(Z, np.where(COLS < 40, 12.0, outside_um), shape=SHAPE), Z)
    # (measured: 1918-1919 of the 1920 points right of column 50; the rest the refinement's codes)
    assert share(res, "out_of_range", np.s_[:, 50:]) > 0.98
    assert share(res, "valid", np.s_[:, 5:30]) > 0.98


def test_an_untextured_patch_has_no_contrast():
    rng = np.random.default_rng(1)
    stack = synthetic_stack(Z, np.full(SHAPE, 12.0), shape=SHAPE).astype(np.float32)
    stack[:, :, 40:] = 120.0 + rng.normal(0.0, 1.0, (Z.size, SHAPE[0], 40))  # flat grey with sensor noise
    res = shape_from_focus(np.clip(stack, 0, 255).astype(np.uint8), Z)
    patch = np.s_[:, 55:]  # further than a coarse window (17 px) from the texture
    assert share(res, "valid", patch) == 0.0
    # (measured: 1594 of 1600 no contrast, 6 multimodal: noise curves with two chance peaks)
    assert share(res, "no_contrast", patch) > 0.95
    assert share(res, "valid", np.s_[:, 5:25]) > 0.98


def two_layer_stack(seed: int) -> np.ndarray:
    """Two textures seen at once, one sharp at 4 µm, the other at 20 µm (a transparent film over a surface): every
    focus curve has two peaks of about the same height."""
    near = synthetic_stack(Z, np.full(SHAPE, 4.0), shape=SHAPE, seed=seed).astype(np.float32)
    far = synthetic_stack(Z, np.full(SHAPE, 20.0), shape=SHAPE, seed=seed + 1).astype(np.float32)
    return ((near + far) / 2).astype(np.uint8)


def test_two_focus_peaks_are_multimodal_and_isolated_survivors_unconfirmed():
    res = shape_from_focus(two_layer_stack(1), Z)
    # (measured on seeds 1-3: 6-7 % multimodal, 1.1-1.5 % unconfirmed; the heights flip between the layers, so
    # most of the rest goes to the discontinuity and outlier tests)
    assert share(res, "multimodal") > 0.03
    unconfirmed = res.rejection == REJECTION["unconfirmed"]
    assert unconfirmed.sum() > 10
    # confirming neighbours: the points the refinement kept (valid, or dropped only for their final uncertainty)
    kept = np.isin(res.rejection, (REJECTION["valid"], REJECTION["inconsistent"])).astype(np.float32)
    # under a quarter of the 5 x 5 box, counting the point itself (1/25) where it was kept
    assert (box_mean(kept, 5)[unconfirmed] < 0.25 + 1 / 25 + 1e-6).all()  # 1e-6: float32 box sums of 25 ones
    # one of the two textures alone: nothing multimodal
    single = shape_from_focus(synthetic_stack(Z, np.full(SHAPE, 4.0), shape=SHAPE, seed=1), Z)
    assert share(single, "multimodal") == 0.0 and share(single, "valid") > 0.99


def test_a_step_rejects_the_band_next_to_it_as_discontinuity():
    res = shape_from_focus(synthetic_stack(Z, np.where(COLS < 40, 6.0, 20.0), shape=SHAPE), Z)
    cols = np.nonzero(res.rejection == REJECTION["discontinuity"])[1]
    # (measured: 461 points in columns 35-44) half a 5 px window either side of the 3 px band where the median
    # jumps, plus one pixel of blur
    assert cols.size > 5 * SHAPE[0] and cols.min() >= 34 and cols.max() <= 45


def test_points_off_their_neighbours_median_are_outliers():
    # a noisy tilted plane and an outlier limit of 0.05 Z steps: the raw heights' scatter exceeds it
    res = shape_from_focus(synthetic_stack(Z, 4.0 + 0.2 * COLS, shape=SHAPE, noise=4.0), Z, outlier_steps=0.05)
    assert share(res, "outlier") > 0.05  # (measured: 538 of 5120)
    assert not res.valid[res.outliers].any() and (res.rejection[res.outliers] == REJECTION["outlier"]).all()
    assert (res.rejection == REJECTION["outlier"]).sum() == res.outliers.sum()


def test_a_rough_surface_is_inconsistent_after_refinement():
    rng = np.random.default_rng(4)
    rough = cv2.GaussianBlur(rng.normal(0.0, 1.0, SHAPE).astype(np.float32), (0, 0), 1.0)
    rough *= 2.0 / rough.std()  # 2 µm RMS, one Z step, over a few pixels: the 5 x 5 windows mix heights
    res = shape_from_focus(synthetic_stack(Z, 12.0 + rough, shape=SHAPE), Z)
    # (measured: 537 of 5120)
    assert share(res, "inconsistent") > 0.05
    smooth = shape_from_focus(synthetic_stack(Z, np.full(SHAPE, 12.0), shape=SHAPE), Z)
    assert share(smooth, "inconsistent") == 0.0


def test_points_below_min_confidence_say_so():
    stack = synthetic_stack(Z, 4.0 + 0.2 * COLS, shape=SHAPE)
    res = shape_from_focus(stack, Z, min_confidence=0.75)
    low = res.rejection == REJECTION["low_confidence"]
    # (measured: 241 of 5120; the confidence spans 0.75-0.84 between its 5th and 95th percentiles)
    assert low.any() and (res.confidence[low] < 0.75).all()
    # every point below the threshold is rejected for it, none for anything else here
    assert np.array_equal(low, res.confidence < 0.75)


def test_docs_table_lists_every_code_once():
    text = (Path(__file__).resolve().parents[1] / "docs" / "processing.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", text, flags=re.MULTILINE)
    assert [(int(c), n) for c, n in rows] == [(c, name) for c, (name, _) in REJECTION_CODES.items()]


# -- the service ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    from service.client import Client
    from tests.test_api_support import ServerProcess, write_config

    root = tmp_path_factory.mktemp("rejection")
    server = ServerProcess(root / "data", write_config(root / "head.toml", "step", 30.0)).start()
    try:
        with Client(server.url, server.key) as client:
            # the simulated 30 µm step, the sweep starting on its lower level: its lowest points peak at the
            # first slice
            job = client.submit({"kind": "zsweep", "z_um": {"start": 0.0, "stop": 36.0, "step": 2.0},
                                 "exposure_us": 1500, "light": {"A": 60}, "outputs": ["sff"]})
            done = client.wait(job.id)
            assert done.state == "succeeded", done.error
            names = {r.name for r in client.results(job.id).items}
            files = {name: client.download(job.id, name, root / name)
                     for name in ("depth.tiff", "rejection.tiff", "report.json")}
            yield names, files
    finally:
        server.stop()


def test_the_service_writes_rejection_tiff_with_its_code_table_and_counts(finished_sweep):
    names, files = finished_sweep
    assert "rejection.tiff" in names
    depth = tifffile.imread(files["depth.tiff"])
    with tifffile.TiffFile(files["rejection.tiff"]) as tif:
        rejection = tif.asarray()
        info = json.loads(tif.imagej_metadata["Info"])
    assert rejection.dtype == np.uint8 and rejection.shape == depth.shape
    assert np.array_equal(rejection == 0, np.isfinite(depth))
    assert info["codes"] == {str(c): {"name": n, "meaning": m} for c, (n, m) in REJECTION_CODES.items()}
    report = json.loads(files["report.json"].read_text())
    assert report["sff"]["rejection_counts"] == rejection_counts(rejection)
    assert report["sff"]["rejection_counts"]["valid"] == int(np.isfinite(depth).sum())
    assert set(np.unique(rejection)) - {0}, "the sweep's first slice on the lower level leaves points unmeasured"
