"""Shape from focus on synthetic arrays: focus measures, peak interpolation, accumulator, guided filter, bad input.

Accuracy against the simulator's ground truth is in test_sff_accuracy.py.
"""

from __future__ import annotations

import sys
import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest

from processing.focus import MEASURES, focus_measure
from processing.guided import guided_filter
from processing.sff import FocusAccumulator, locate_peak, shape_from_focus, slice_table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from bench_focus import textbook_shape_from_focus  # noqa: E402

TEXTBOOK = dict(measure="tenengrad", window=9, interpolation="gaussian", interp_step=1, refine=False,
                min_confidence=0.0, max_uncertainty_um=float("inf"))


def synthetic_stack(z_um, surface_um, shape=(64, 80), seed=0, blur_per_um=0.35, noise=1.0):
    """A textured plane whose blur grows with |z - surface|: each pixel is sharpest at its own surface height.

    Every slice blends the texture blurred at the defocus of each pixel (rendered at a ladder of blurs and picked
    per pixel), with Gaussian noise, as uint8.
    """
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 1.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    frames = []
    for z in z_um:
        sigma = 0.5 + blur_per_um * np.abs(z - surface_um)
        ladder = np.linspace(0.5, sigma.max() + 1e-3, 24)
        levels = np.stack([cv2.GaussianBlur(tex, (0, 0), s) for s in ladder])
        pick = np.clip(np.searchsorted(ladder, sigma), 0, len(ladder) - 1)
        img = np.take_along_axis(levels, pick[None], 0)[0]
        frames.append(np.clip(40 + 170 * img + rng.normal(0, noise, shape), 0, 255).astype(np.uint8))
    return np.stack(frames)


# --- focus measures -------------------------------------------------------------------------------------------

def test_tenengrad_of_a_ramp_is_the_squared_sobel_response():
    # Sobel x of a ramp with slope s (grey levels per pixel) is 8 s; Tenengrad = (8 s)^2 in [0,1] units.
    slope = 3.0
    ramp = np.tile(np.arange(40, dtype=np.float64) * slope, (30, 1)).astype(np.uint8)
    f = focus_measure(ramp, "tenengrad", 5)
    assert f[10:20, 10:30] == pytest.approx((8 * slope / 255.0) ** 2, rel=1e-5)


def test_gray_level_variance_of_a_checkerboard():
    board = (np.indices((30, 30)).sum(0) % 2 * 255).astype(np.uint8)
    # A 3x3 window holds 5 of one colour and 4 of the other: variance 20/81 of the [0, 1] range.
    assert focus_measure(board, "glv", 3)[5:-5, 5:-5] == pytest.approx(20 / 81, rel=1e-5)


@pytest.mark.parametrize("measure", MEASURES)
def test_every_measure_peaks_at_the_sharp_slice(measure):
    z = np.arange(11) * 2.0
    stack = synthetic_stack(z, np.full((64, 80), 10.0))
    focus = np.stack([focus_measure(im, measure, 7) for im in stack])
    assert (np.argmax(focus, axis=0)[8:-8, 8:-8] == 5).mean() > 0.99


def test_focus_measure_rejects_bad_input():
    img = np.zeros((10, 10), np.uint8)
    with pytest.raises(ValueError, match="measure must be one of"):
        focus_measure(img, "brenner")
    with pytest.raises(ValueError, match="window must be an odd integer"):
        focus_measure(img, "tenengrad", 4)
    with pytest.raises(ValueError, match="needs window >= 3"):
        focus_measure(img, "glv", 1)
    with pytest.raises(ValueError, match="dtype must be"):
        focus_measure(img.astype(np.int32))
    with pytest.raises(ValueError, match="must be 2-D"):
        focus_measure(np.zeros((3, 10, 10), np.uint8))
    with pytest.raises(ValueError, match="NaN or infinite"):
        focus_measure(np.full((10, 10), np.nan, np.float32))


# --- peak interpolation ---------------------------------------------------------------------------------------

def _curve_tracker_inputs(z, f):
    k = int(np.argmax(f))
    around = {d: np.array([f[k + d]], np.float32) for d in (-2, -1, 1, 2) if 0 <= k + d < len(z)}
    for d in (-2, -1, 1, 2):
        around.setdefault(d, np.array([0.0], np.float32))
    return np.array([k]), np.array([f[k]], np.float32), around


@pytest.mark.parametrize("step", [1, 2])
def test_gaussian_interpolation_is_exact_for_a_gaussian_curve_on_a_non_uniform_descending_grid(step):
    z = np.array([30.0, 27.5, 26.0, 23.0, 21.5, 19.0, 17.0, 14.5, 12.0])
    peak, sigma = 20.37, 3.0
    f = np.exp(-((z - peak) ** 2) / (2 * sigma**2)).astype(np.float32)
    index, best, around = _curve_tracker_inputs(z, f)
    if step == 1:
        around = {d: around[d] for d in (-1, 1)}
    depth, _, ok = locate_peak(index, best, around, z, "gaussian")
    assert ok[0] and depth[0] == pytest.approx(peak, abs=1e-3)


def test_quadratic_interpolation_is_exact_for_a_parabola():
    z = np.arange(7) * 3.0
    f = (100.0 - (z - 8.2) ** 2).astype(np.float32)
    index, best, around = _curve_tracker_inputs(z, f)
    depth, _, ok = locate_peak(index, best, {d: around[d] for d in (-1, 1)}, z, "quadratic")
    assert ok[0] and depth[0] == pytest.approx(8.2, abs=1e-4)


def test_peaks_at_the_ends_of_the_sweep_are_invalid():
    z = np.arange(6) * 2.0
    surface = np.full((40, 40), 10.0)  # sharpest at the last slice: the focus may lie beyond the sweep
    res = shape_from_focus(synthetic_stack(z, surface, (40, 40)), z, refine=False, min_confidence=0.0)
    assert np.isnan(res.depth_um[res.index == 5]).all()
    assert (res.index == 5).mean() > 0.9


@pytest.mark.parametrize("n_slices", [40, 256, 300])
def test_slice_tables_are_looked_up_exactly_on_frames_and_points(n_slices):
    # cv2.LUT on frames of sweeps up to 256 slices, numpy's gather beyond and for 1-D point arrays: the same values
    rng = np.random.default_rng(2)
    table = rng.normal(0.0, 100.0, n_slices).astype(np.float32)
    index = rng.integers(0, n_slices, (37, 53)).astype(np.uint16)
    np.testing.assert_array_equal(slice_table(table, index), table[index])
    np.testing.assert_array_equal(slice_table(table, index[0]), table[index[0]])
    flags = table > 0
    np.testing.assert_array_equal(slice_table(flags.view(np.uint8), index).view(bool), flags[index])


# --- accumulator and batch ------------------------------------------------------------------------------------

@pytest.mark.parametrize("options", [{}, TEXTBOOK, dict(interp_step=2, measure="sml", window=7)])
def test_batch_and_accumulator_give_identical_results(options):
    z = np.array([40.0, 37.0, 35.5, 33.0, 30.0, 28.0, 26.5, 24.0, 21.0, 19.0, 17.5, 15.0])  # descending, uneven
    yy, xx = np.indices((64, 80))
    surface = 22.0 + 0.12 * xx + 0.05 * yy
    stack = synthetic_stack(z, surface)
    batch = shape_from_focus(stack, z, **options)
    acc = FocusAccumulator(**options)
    for image, zk in zip(stack, z):
        acc.add(image, zk)
    single = acc.result()
    for name in ("depth_um", "confidence", "all_in_focus", "index", "depth_raw_um", "uncertainty_um", "scale",
                 "rejection"):
        np.testing.assert_array_equal(getattr(batch, name), getattr(single, name), err_msg=name)
    assert batch.options == single.options


def test_a_caller_measured_score_runs_the_same_pipeline():
    z = np.arange(12) * 2.0
    yy, xx = np.indices((64, 80))
    stack = synthetic_stack(z, 6.0 + 0.1 * xx + 0.02 * yy)
    batch = shape_from_focus(stack, z)
    acc = FocusAccumulator()
    window = acc.options["window"]
    for image, zk in zip(stack, z):
        acc.add_scored(image, zk, focus_measure(image, "tenengrad", window))
    np.testing.assert_array_equal(acc.result().depth_um, batch.depth_um)

    image = stack[0]
    with pytest.raises(ValueError, match=r"score must be a float32 array of the image's shape \(64, 80\), got "
                                         r"float64 \(64, 80\)"):
        FocusAccumulator().add_scored(image, 0.0, np.zeros(image.shape))
    with pytest.raises(ValueError, match="score must be finite"):
        FocusAccumulator().add_scored(image, 0.0, np.full(image.shape, np.nan, np.float32))
    with pytest.raises(ValueError, match="add_scored needs an accumulator without edges=True"):
        FocusAccumulator(edges=True).add_scored(image, 0.0, np.zeros(image.shape, np.float32))


def test_textbook_options_match_the_full_volume_textbook_implementation():
    z = np.arange(14) * 2.0
    yy, xx = np.indices((64, 80))
    stack = synthetic_stack(z, 6.0 + 0.15 * xx + 0.05 * yy)
    ours = shape_from_focus(stack, z, **TEXTBOOK).depth_um
    reference = textbook_shape_from_focus(stack, z)
    same_nan = np.isnan(ours) == np.isnan(reference)
    assert same_nan.mean() > 0.999
    both = np.isfinite(ours) & np.isfinite(reference)
    assert (np.abs(ours[both] - reference[both]) < 1e-3).mean() > 0.999


def test_uint16_and_float_stacks_measure_like_uint8():
    z = np.arange(12) * 2.0
    yy, xx = np.indices((64, 80))
    stack8 = synthetic_stack(z, 5.0 + 0.15 * xx)
    for refine, atol in ((False, 1e-3), (True, 0.05)):
        d8 = shape_from_focus(stack8, z, refine=refine).depth_um
        d16 = shape_from_focus(stack8.astype(np.uint16) * 257, z, refine=refine).depth_um
        # Float images are taken as they are; the refinement's guide is their min-max range, not [0, 255]: a
        # slightly different guided filter.
        dfl = shape_from_focus(stack8.astype(np.float32) / 255.0, z, refine=refine).depth_um
        np.testing.assert_allclose(d16, d8, atol=1e-3)
        np.testing.assert_allclose(dfl, d8, atol=atol)


def test_accumulator_memory_does_not_grow_with_the_number_of_slices():
    float_frame = 256 * 256 * 4

    def peaks(n_slices):
        """Peak traced bytes while the slices go in, and while the result is computed."""
        z = np.linspace(0.0, 24.0, n_slices)
        yy, xx = np.indices((256, 256))
        stack = synthetic_stack(z, 4.0 + 0.06 * xx + 0.02 * yy, shape=(256, 256))
        acc = FocusAccumulator()
        tracemalloc.start()
        for image, zk in zip(stack, z):
            acc.add(image, zk)
        sweep = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        acc.result()
        finish = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return sweep, finish

    (sweep8, finish8), (sweep40, finish40) = peaks(8), peaks(40)
    assert sweep40 < 1.05 * sweep8
    # the state: best, neighbours, index, three intensity frames, sum, and the coarse scale's tracker (with its
    # runner-up) on a 4x coarser grid (about 1/2 frame), plus the same on the half-resolution slices (a quarter
    # of it); measured 12.8 frames
    assert sweep40 < 14 * float_frame
    assert finish40 < 1.25 * finish8
    # frame-sized temporaries of the fit, the uncertainty and the refinement, not K of them (measured 43.9: the
    # half-resolution pipeline's finish runs while the full one's maps are held)
    assert finish40 < 48 * float_frame


def test_textureless_points_get_low_confidence_and_no_height():
    z = np.arange(12) * 2.0
    stack = synthetic_stack(z, np.full((64, 80), 11.0), noise=1.5)
    flat = np.random.default_rng(3).normal(120, 1.5, (12, 64, 40))  # noise only in the right half
    stack[:, :, 40:] = np.clip(flat, 0, 255).astype(np.uint8)
    res = shape_from_focus(stack, z)
    assert np.isnan(res.depth_um[:, 55:]).all()
    assert np.isnan(res.uncertainty_um[:, 55:]).all() and (res.scale[:, 55:] == 255).all()
    assert res.confidence[:, 55:].mean() < 0.4 < res.confidence[8:-8, 8:30].min()
    left = res.depth_um[8:-8, 8:30]
    assert np.isfinite(left).mean() > 0.99 and np.nanmax(np.abs(left - 11.0)) < 1.0


# --- guided filter --------------------------------------------------------------------------------------------

def test_guided_filter_with_coordinate_channels_keeps_a_noisy_plane_flat_up_to_the_border():
    rng = np.random.default_rng(0)
    yy, xx = np.indices((96, 128), dtype=np.float32)
    plane = 3.0 + 0.4 * xx - 0.2 * yy
    noisy = plane + rng.normal(0, 0.5, plane.shape).astype(np.float32)
    grey = guided_filter(np.full(plane.shape, 0.5, np.float32), noisy, 8, 0.05)
    planar = guided_filter([xx, yy], noisy, 8, 0.01)
    border = np.zeros(plane.shape, bool)
    border[:4], border[-4:], border[:, :4], border[:, -4:] = True, True, True, True
    assert np.sqrt(np.mean((planar - plane) ** 2)) < 0.1  # noise 0.5 averaged over a 17x17 window
    assert np.abs(planar - plane)[border].max() < 0.5
    assert np.abs(grey - plane)[border].mean() > 1.0  # a box-like filter flattens a slope at the border


def test_guided_filter_follows_guide_edges_and_ignores_zero_weight_points():
    guide = np.zeros((40, 40), np.float32)
    guide[:, 20:] = 1.0
    src = 10.0 * guide
    src[5, 5] = np.nan  # a hole: weight 0
    w = np.ones_like(src)
    w[5, 5] = 0.0
    out = guided_filter(guide, src, 4, 1e-4, w)
    np.testing.assert_allclose(out, 10.0 * guide, atol=0.01)


def test_fast_guided_filter_approximates_the_exact_one():
    rng = np.random.default_rng(2)
    yy, xx = np.indices((128, 160), dtype=np.float32)
    smooth = np.sin(xx / 25.0) * 5 + yy * 0.1
    noisy = smooth + rng.normal(0, 0.3, smooth.shape).astype(np.float32)
    exact = guided_filter([xx, yy], noisy, 8, 0.01)
    fast = guided_filter([xx, yy], noisy, 8, 0.01, subsample=4)
    assert np.sqrt(np.mean((fast - exact) ** 2)) < 0.1


def test_fast_guided_filter_keeps_a_plane_on_a_grid_not_divisible_by_the_factor():
    yy, xx = np.indices((101, 131), dtype=np.float32)
    plane = 2.0 + 0.3 * xx - 0.1 * yy
    out = guided_filter([xx, yy], plane, 8, 0.01, subsample=4)
    assert out.shape == plane.shape and np.abs(out - plane).max() < 0.01


def test_guided_filter_rejects_bad_arguments():
    g = np.zeros((10, 10), np.float32)
    with pytest.raises(ValueError, match="radius must be a positive integer"):
        guided_filter(g, g, 0, 0.1)
    with pytest.raises(ValueError, match="eps must be positive"):
        guided_filter(g, g, 2, 0.0)
    with pytest.raises(ValueError, match="differs from src shape"):
        guided_filter(g, np.zeros((10, 11), np.float32), 2, 0.1)
    with pytest.raises(ValueError, match="weights must be finite and non-negative"):
        guided_filter(g, g, 2, 0.1, weights=-np.ones((10, 10)))
    with pytest.raises(ValueError, match="subsample must be a positive integer"):
        guided_filter(g, g, 2, 0.1, subsample=0)


# --- bad input ------------------------------------------------------------------------------------------------

STACK = np.zeros((5, 16, 16), np.uint8)


@pytest.mark.parametrize("stack, z, message", [
    (STACK, [0, 1, 2, 3], "z_um has 4 heights but the stack has 5 slices"),
    (STACK[:2], [0, 1], "need at least 3 slices"),
    (STACK, [0, 1, np.nan, 3, 4], "NaN or infinite"),
    (STACK, [0, 1, 1, 3, 4], "duplicate heights"),
    (STACK, [0, 2, 1, 3, 4], "strictly monotonic"),
    (STACK, [[0, 1, 2, 3, 4]], "must be 1-D"),
    (STACK, ["a", "b", "c", "d", "e"], "must be numeric"),
    (STACK.astype(np.int32), [0, 1, 2, 3, 4], "dtype must be uint8, uint16, float32 or float64"),
    (STACK.astype(bool), [0, 1, 2, 3, 4], "dtype must be"),
    (STACK[0], [0, 1, 2, 3, 4], "must be 3-D"),
    (STACK.tolist(), [0, 1, 2, 3, 4], "must be a numpy array"),
    (np.full((5, 16, 16), np.nan, np.float32), [0, 1, 2, 3, 4], "stack contains NaN"),
])
def test_bad_input_raises_a_value_error_naming_the_problem(stack, z, message):
    with pytest.raises(ValueError, match=message):
        shape_from_focus(stack, z)


@pytest.mark.parametrize("options, message", [
    (dict(windw=5), "unknown option"),
    (dict(window=6), "window must be an odd integer"),
    (dict(measure="fft"), "measure must be one of"),
    (dict(interpolation="cubic"), "interpolation must be one of"),
    (dict(interp_step=3), "interp_step must be 1 or 2"),
    (dict(min_confidence=1.5), "min_confidence must be in"),
    (dict(confidence_window=0), "confidence_window must be an odd integer"),
    (dict(guided_radius=0), "guided_radius must be a positive integer"),
    (dict(guided_eps=0), "guided_eps must be positive"),
    (dict(guided_subsample=0), "guided_subsample must be a positive integer"),
    (dict(outlier_steps=-1), "outlier_steps must be positive or None"),
])
def test_bad_options_raise_a_value_error_naming_the_option(options, message):
    with pytest.raises(ValueError, match=message):
        shape_from_focus(STACK, [0, 1, 2, 3, 4], **options)


def test_accumulator_rejects_inconsistent_slices():
    acc = FocusAccumulator()
    acc.add(np.zeros((16, 16), np.uint8), 0.0)
    acc.add(np.zeros((16, 16), np.uint8), 1.0)
    with pytest.raises(ValueError, match="the sweep started with"):
        acc.add(np.zeros((16, 17), np.uint8), 2.0)
    with pytest.raises(ValueError, match="the sweep started with"):
        acc.add(np.zeros((16, 16), np.uint16), 2.0)
    with pytest.raises(ValueError, match="repeats the height of slice 1"):
        acc.add(np.zeros((16, 16), np.uint8), 1.0)
    with pytest.raises(ValueError, match="breaks the monotonic order"):
        acc.add(np.zeros((16, 16), np.uint8), -1.0)
    with pytest.raises(ValueError, match="z_um must be finite"):
        acc.add(np.zeros((16, 16), np.uint8), float("nan"))
    with pytest.raises(ValueError, match="need at least 3 slices"):
        acc.result()
    with pytest.raises(ValueError, match="no slices added yet"):
        FocusAccumulator().result()


def test_processing_imports_nothing_else_of_omm3d():
    import subprocess

    code = ("import sys, processing.sff, processing.eff, processing.export, processing.guided, processing.focus; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'drivers', 'service', 'api_schemas'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[1], check=True)
    assert out.stdout.strip() == "[]"
