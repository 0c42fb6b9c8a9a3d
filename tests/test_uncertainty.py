"""Per-point height uncertainty of shape and edge from focus (issue 12): the noise model's parts against theory
and Monte Carlo, calibration on a held-out real-photo scene, the validity option, the edge checks."""

from __future__ import annotations

import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import realtex_data  # noqa: E402
from bench.bench_realtex import near_jump  # noqa: E402
from processing.eff import edge_from_focus  # noqa: E402
from processing.sff import HALF_COARSE_LIMIT, FocusAccumulator, shape_from_focus  # noqa: E402
from processing.uncertainty import SensorNoise, unit_noise, vertex_sigma, wrong_peak_probability  # noqa: E402

DZ_UM = realtex_data.DZ_UM


def test_the_tenengrad_of_unit_noise_has_the_sobel_kernels_energy():
    # Each Sobel kernel's squared weights sum to 12, so white noise of unit variance gives E[Gx^2 + Gy^2] = 24.
    # 512^2 samples of a 5x5 mean: the Monte Carlo mean is within 1 % (its relative spread is ~0.3 %).
    q1, v1 = unit_noise("tenengrad", 5)
    assert q1 == pytest.approx(24.0, rel=0.01)
    # averaging over a larger window leaves the mean and shrinks the variance (9x9 against 5x5: measured 0.37)
    q9, v9 = unit_noise("tenengrad", 9)
    assert q9 == pytest.approx(q1, rel=0.01) and v9 < 0.5 * v1


@pytest.mark.parametrize("gaussian", [True, False])
def test_vertex_sigma_matches_monte_carlo(gaussian):
    rng = np.random.default_rng(7)
    u = np.array([-1.0, 0.0, 1.0])
    curve = np.exp(-(u - 0.3) ** 2 / (2 * 1.5**2))
    sd = 0.002 * curve + 0.0005
    sigma = vertex_sigma(*(np.array([c], np.float32) for c in curve), *(np.array([s * s], np.float32)
                                                                        for s in (sd[0], sd[1], sd[2])),
                         2.0, gaussian)
    samples = curve + rng.standard_normal((200_000, 3)) * sd
    values = np.log(samples) if gaussian else samples
    vertex = 2.0 * (values[:, 0] - values[:, 2]) / (2 * (values[:, 0] - 2 * values[:, 1] + values[:, 2]))
    # 200k samples: the standard deviation's own relative spread is 1/sqrt(2 N) = 0.16 %; first-order
    # propagation at 0.2 % noise is exact to well under 1 %
    assert sigma[0] == pytest.approx(vertex.std(), rel=0.02)


def test_a_curve_without_a_peak_has_infinite_uncertainty():
    ones = np.ones(1, np.float32)
    assert np.isinf(vertex_sigma(ones, ones, 2 * ones, ones, ones, ones, 1.0, True)[0])


def test_the_wrong_peak_bound_falls_with_the_peaks_prominence():
    floor = np.full(3, 10.0)
    p = wrong_peak_probability(np.array([10.0, 14.0, 30.0]), floor, np.ones(3), np.ones(3), 20)
    assert p[0] == 1.0  # a peak no higher than the floor: clipped
    assert 1e-12 < p[1] < 1.0  # z = 4 / sqrt(2): 20 Q(2.83) = 0.047
    assert p[2] == 0.0  # z = 14: below 1e-19, not evaluated


def test_sensor_noise_recovers_read_and_shot_noise_from_a_sweep():
    # Smooth, slowly changing images (a defocused gradient) with read noise 2 DN and shot noise 0.05 DN^2 per
    # DN: variance 4 + 0.05 I (+ the 8-bit quantisation's 1/12 DN^2). Seeds 0-4 gave the variance at 50, 128
    # and 200 DN within 8.5 % (the line's two coefficients trade off against each other: a within 23 %); the
    # bound allows 1.5 times that.
    rng = np.random.default_rng(0)
    yy, xx = np.indices((240, 320))
    base = 30.0 + 190.0 * xx / 319.0
    noise = SensorNoise()
    for k in range(20):
        image = base + 3.0 * np.sin(yy / 40.0 + 0.1 * k)
        noisy = image + rng.standard_normal(image.shape) * np.sqrt(4.0 + 0.05 * image)
        noise.add(np.clip(np.rint(noisy), 0, 255).astype(np.uint8))
    intensity = np.array([50.0, 128.0, 200.0])
    np.testing.assert_allclose(noise.variance(intensity), 4.0 + 1.0 / 12.0 + 0.05 * intensity, rtol=0.13)


@lru_cache(maxsize=None)
def held_out_step(seed: int = 0):
    """The 83 µm step under a held-out photograph (scikit-image's 'page'), never used for tuning."""
    assert "page" in realtex_data.HELD_OUT
    return realtex_data.sweep("83 µm step, brick / smooth photos", "page", seed)


def test_uncertainty_is_calibrated_on_a_held_out_real_photo_scene():
    sw = held_out_step()
    res = shape_from_focus(sw.stack, sw.z_um)
    valid = res.valid
    err = np.abs(res.depth_um - sw.height_um)[valid]
    within = np.mean(err <= 2 * res.uncertainty_um[valid])
    # Seeds 0-4 measured 0.973-0.983 (spread 0.01); the band is the 90-98 % goal with its top widened by
    # that spread, and twice the spread below the lowest seed.
    assert 0.95 <= within <= 0.99
    # seed 0: 0.581 (0.592 before the stricter limit on the half-resolution coarse grid, 0.490 before the
    # half-resolution scales): the page's smooth margins have no texture at any scale
    assert valid.mean() > 0.55
    assert np.mean(err > 2 * DZ_UM) < 0.005
    # NaN exactly where there is no height; the scale map says how each point was measured
    np.testing.assert_array_equal(np.isfinite(res.uncertainty_um), valid)
    counts = res.options["scale_counts"]
    for name, code in (("fine", 0), ("coarse", 1), ("half", 2), ("half_coarse", 3), ("invalid", 255)):
        assert counts[name] == np.count_nonzero(res.scale == code)
    assert counts["invalid"] == (~valid).sum() and counts["coarse"] > 0 and counts["half_coarse"] > 0
    # the half-resolution coarse grid fills only within its stricter share of the limit, the half-resolution window
    # up to the limit itself (seed 0: its largest 0.71 of it)
    half_coarse = res.uncertainty_um[res.scale == 3]
    assert half_coarse.max() <= HALF_COARSE_LIMIT * res.options["max_uncertainty_um"]
    assert res.uncertainty_um[res.scale == 2].max() > HALF_COARSE_LIMIT * res.options["max_uncertainty_um"]


def test_edge_heights_on_a_held_out_step_have_few_gross_errors():
    sw = held_out_step()
    res = edge_from_focus(sw.stack, sw.z_um)
    truth = sw.height_um[res.rows, res.cols]
    keep = ~near_jump(sw.height_um)[res.rows, res.cols]  # on the step the truth is undefined within the blur
    err = (res.z_um - truth)[keep] / DZ_UM
    assert keep.sum() > 5000
    assert np.mean(np.abs(err) > 2) < 0.01  # seeds 0-4: 0.0000 (the issue measured 33.7 % before)
    assert np.sqrt(np.mean(err**2)) <= 0.25  # seeds 0-4: 0.148-0.156
    side = res.cols + 0.3 * res.rows - (sw.height_um.shape[1] / 2 + 0.3 * sw.height_um.shape[0] / 2)
    high, low = side > 12, side < -12
    assert np.median(res.z_um[high]) - np.median(res.z_um[low]) == pytest.approx(83.0, rel=0.01)
    sigma = res.uncertainty_um[res.rows, res.cols]
    assert np.isfinite(sigma).all() and (sigma <= res.options["max_uncertainty_um"]).all()
    assert res.options["edge_points"] == res.edges.sum() >= res.z_um.size + sum(res.options["dropped"].values())


def test_the_validity_limit_selects_points_by_their_uncertainty():
    sw = held_out_step()
    default = shape_from_focus(sw.stack, sw.z_um)
    assert default.options["max_uncertainty_um"] == pytest.approx(0.75 * DZ_UM)
    strict = shape_from_focus(sw.stack, sw.z_um, max_uncertainty_um=0.3 * DZ_UM)
    loose = shape_from_focus(sw.stack, sw.z_um, max_uncertainty_um=1.5 * DZ_UM)
    assert strict.valid.sum() < default.valid.sum() < loose.valid.sum()
    for res in (strict, default, loose):
        assert (res.uncertainty_um[res.valid] <= res.options["max_uncertainty_um"]).all()
    # a stricter limit keeps the more certain points, so their errors are smaller
    rmse = [np.sqrt(np.nanmean((r.depth_um - sw.height_um) ** 2)) for r in (strict, default, loose)]
    assert rmse[0] < rmse[1] < rmse[2]


def test_streamed_and_batch_uncertainty_are_identical():
    sw = held_out_step()
    batch = shape_from_focus(sw.stack, sw.z_um)
    acc = FocusAccumulator(edges=True)
    for image, z in zip(sw.stack, sw.z_um):
        acc.add(image, z)
    streamed = acc.result()
    for name in ("depth_um", "uncertainty_um", "scale"):
        np.testing.assert_array_equal(getattr(batch, name), getattr(streamed, name), err_msg=name)
    edges_batch, edges_streamed = edge_from_focus(sw.stack, sw.z_um), edge_from_focus(acc)
    np.testing.assert_array_equal(edges_batch.uncertainty_um, edges_streamed.uncertainty_um)
    assert edges_batch.options == edges_streamed.options


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), "1", True])
def test_a_bad_uncertainty_limit_raises_a_value_error_naming_it(value):
    stack = np.zeros((5, 16, 16), np.uint8)
    z = np.arange(5) * 2.0
    with pytest.raises(ValueError, match="max_uncertainty_um must be a positive number of µm or None"):
        shape_from_focus(stack, z, max_uncertainty_um=value)
    with pytest.raises(ValueError, match="max_uncertainty_um must be a positive number of µm or None"):
        edge_from_focus(stack, z, max_uncertainty_um=value)


def test_pure_noise_gets_no_height_and_no_uncertainty():
    rng = np.random.default_rng(5)
    stack = np.clip(rng.normal(120, 2.0, (15, 96, 96)), 0, 255).astype(np.uint8)
    res = shape_from_focus(stack, np.arange(15) * 3.0)
    assert not res.valid.any() and np.isnan(res.uncertainty_um).all() and (res.scale == 255).all()


def test_the_runner_up_is_the_second_mode_and_raises_the_wrong_peak_bound():
    from processing.sff import _PeakTracker
    from processing.uncertainty import peak_uncertainty

    # two curves per frame (left and right half): one peak at slice 2, and the same with a second mode at 7
    single = [1.0, 2.0, 5.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    double = [1.0, 2.0, 5.0, 2.0, 1.0, 1.0, 2.0, 4.8, 2.0, 1.0]
    tracker = _PeakTracker((8, 8), 1, None, keep_sum=True, runner_up=True)
    for a, b in zip(single, double):
        frame = np.full((8, 8), a, np.float32)
        frame[:, 4:] = b
        tracker.add(frame, None)
    assert tracker.second[0, 0] == 1.0  # slices more than 2 from slice 2 (0 and 5-9) are all 1
    assert tracker.second[0, 7] == 4.8
    u = peak_uncertainty(tracker.best, tracker.around[-1], tracker.around[1], tracker.total, tracker.count,
                         np.full((8, 8), 1e-4, np.float32), second=tracker.second, measure="tenengrad", window=5,
                         factor=1, intensity_scale=1.0, spacing_um=3.0, range_um=27.0, gaussian=True)
    # noise 0.01 (focus-value noise about 0.05 at 5): the single peak stands far above its floor (bound 0); the
    # runner-up 0.2 below the peak is about 2.8 combined sigmas away: Q(2.83) = 0.0024 (measured 0.00235; the
    # tolerance covers float32 rounding of the noise terms many times over)
    assert u["wrong_peak"][0, 0] < 1e-9 and u["wrong_peak"][0, 7] == pytest.approx(0.0024, rel=0.05)
    assert u["sigma_um"][0, 7] > u["sigma_um"][0, 0]
