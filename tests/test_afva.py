"""Adaptive focus volume aggregation (processing.afva): the shipped prior, its adaptation, and the pipeline option.

Volumes are small (11 x 32 x 32 simulated pyramids, the simulator's procedural texture, which the prior was not
trained on) and adaptation epochs few; the accuracy against box aggregation on larger scenes and on the held-out
photographs is measured by bench/bench_afva.py (docs/afva.md).
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import torch

from drivers.sim import render_focus_stack, surfaces
from processing.afva import (FOCUS_WINDOWS, HALO_PX, PRIOR_PATH, AfvaNet, aggregate_focus_volume, focus_features,
                             gaussian_fit_depth, load_prior, prior_loss, resolve_device)
from processing.focus import focus_measure
from processing.sff import FocusAccumulator, shape_from_focus

SHAPE = (32, 32)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@cache
def sweep():
    surf = surfaces.truncated_pyramids(SHAPE, 0.69, height_um=15.0, pitch_um=30.0)
    z = np.arange(surf.height_um.min() - 8.0, surf.height_um.max() + 8.0 + 1e-9, 3.0)
    return render_focus_stack(surf, z, seed=0)


@cache
def box_index() -> np.ndarray:
    fs = sweep()
    return shape_from_focus(fs.stack, fs.z_um, refine=False, min_confidence=0.0).index


@cache
def aggregated(epochs: int = 0, seed: int = 0, tile_px: int = 256):
    return aggregate_focus_volume(sweep().stack, box_index(), epochs=epochs, seed=seed, device="cpu",
                                  tile_px=tile_px)


@pytest.fixture(scope="module")
def untrained_prior(tmp_path_factory) -> Path:
    """A prior file holding the network before training (its correction layer is zero)."""
    path = tmp_path_factory.mktemp("prior") / "untrained.pt"
    torch.save(dict(state_dict=AfvaNet(8).state_dict(), record=dict(channels=8)), path)
    return path


def test_the_volume_is_a_softmax_over_depth_of_the_stack_shape():
    r = aggregated()
    fs = sweep()
    assert r.volume.shape == fs.stack.shape and r.volume.dtype == np.float32
    # A float32 softmax over 11 slices sums to 1 within ~11 eps32 (1.3e-6); 1e-5 leaves room for exp rounding.
    assert np.allclose(r.volume.sum(axis=0), 1.0, atol=1e-5)
    assert (r.volume >= 0).all()
    assert r.device == "cpu" and r.tiles == 1 and r.losses == [] and r.train_s < 1e-3  # no adaptation: no step


def test_the_prior_ships_with_the_record_of_its_training():
    net, record = load_prior()
    assert PRIOR_PATH.stat().st_size < 100_000  # a few thousand float32 weights, not a checkpoint of megabytes
    assert record["command"].startswith("python bench/train_afva.py")
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", record["torch"])
    assert isinstance(record["seed"], int) and record["started_utc"].startswith("20")
    from bench.realtex_data import HELD_OUT

    assert record["textures"] and not set(record["textures"]) & set(HELD_OUT)
    # Training changed the correction layer, which starts at zero.
    assert net.tail.weight.abs().max() > 0


def test_the_untrained_network_is_box_aggregation(untrained_prior):
    # With its correction at zero, the volume is the softmax of the log 5 x 5 Tenengrad: the box pipeline's
    # focus volume normalised over depth (plus the floor), and its winner-take-all is the box's.
    fs = sweep()
    r = aggregate_focus_volume(fs.stack, box_index(), device="cpu", prior=untrained_prior)
    focus = np.stack([focus_measure(im, "tenengrad", FOCUS_WINDOWS[0]) for im in fs.stack]).astype(np.float64)
    curve = focus / focus.mean() + 1e-4
    # rtol: exp(log(curve)) in float32 against float64 here, and the 8-bit images scaled to [0, 1] before the
    # Sobel filter here but not in focus_measure (the same up to float32 rounding: measured < 1e-5).
    np.testing.assert_allclose(r.volume, curve / curve.sum(axis=0), rtol=1e-4, atol=1e-7)
    np.testing.assert_array_equal(r.volume.argmax(axis=0), box_index())


def test_features_do_not_depend_on_the_texture_contrast():
    # Halving the contrast around mid grey scales the focus measure by 1/4, which the per-pixel shift removes
    # (up to the floor, 1e-4 of the mean, and float rounding).
    stack = sweep().stack.astype(np.float32)
    low = 0.5 * (stack - 128.0) + 128.0
    a, b = focus_features(stack), focus_features(low)
    assert a.shape == (len(FOCUS_WINDOWS), *stack.shape) and a.max() == 0.0
    np.testing.assert_allclose(a, b, atol=2e-3)


def test_the_prior_improves_on_box_aggregation_before_refinement():
    # The raw winner-take-all + Gaussian depth against the truth on a texture the prior never saw. Measured on
    # this stack (1 and 2 threads alike): box 0.628, prior 0.427 Z steps RMSE (0.68x); 0.85 fails a prior that
    # lost most of its gain, whatever float rounding another CPU's kernels add (a deterministic forward pass).
    fs = sweep()
    opts = dict(refine=False, min_confidence=0.0)
    box = shape_from_focus(fs.stack, fs.z_um, **opts)
    afva = shape_from_focus(fs.stack, fs.z_um, aggregation="afva", afva_device="cpu", **opts)

    def rmse(r):
        ok = np.isfinite(r.depth_raw_um)
        return float(np.sqrt(np.mean((r.depth_raw_um - fs.height_um)[ok] ** 2))) / 3.0
    assert rmse(afva) < 0.85 * rmse(box)


def test_the_gaussian_fit_of_the_training_target_is_the_true_depth():
    # Logits that are a parabola in k peak at t, so the three-point Gaussian recovers t; the prior's loss
    # is lower there than for logits peaking a slice away.
    t = torch.tensor([[3.3, 6.75]])
    k = torch.arange(11, dtype=torch.float32)[:, None, None]
    logits = -0.5 * (k - t) ** 2
    # float32 arithmetic on values of order 10: ~10 eps32
    torch.testing.assert_close(gaussian_fit_depth(logits), t, atol=1e-5, rtol=0)
    mask = torch.ones(1, 2, dtype=torch.bool)
    assert prior_loss(logits, t, mask) < prior_loss(-0.5 * (k - t - 1) ** 2, t, mask)


def test_without_adaptation_the_result_does_not_depend_on_the_seed():
    np.testing.assert_array_equal(aggregated(0, 0).volume, aggregated(0, 7).volume)


def test_adaptation_is_deterministic_under_a_seed_and_changes_with_it():
    a, c = aggregated(3, 0), aggregated(3, 1)
    b = aggregate_focus_volume(sweep().stack, box_index(), epochs=3, seed=0, device="cpu")
    assert np.array_equal(a.volume, b.volume) and a.losses == b.losses and len(a.losses) == 3
    assert not np.array_equal(a.volume, c.volume)
    assert not np.array_equal(a.volume, aggregated().volume)


def test_tiled_inference_matches_whole_volume_inference():
    # 16 px tiles: 4 tiles, each with a 16 px halo, the receptive field radius.
    whole, tiled = aggregated(), aggregated(tile_px=16)
    assert tiled.tiles == 4
    # Measured identical on this CPU; 2e-5 is ~100 eps32 of probabilities <= 1, room for a convolution kernel that
    # sums a tile's border in another order.
    np.testing.assert_allclose(tiled.volume, whole.volume, atol=2e-5)


def test_the_halo_covers_the_receptive_field():
    # An impulse in the input changes the output no further than the receptive field radius (16 px).
    torch.manual_seed(0)
    net = AfvaNet(8).eval()
    torch.nn.init.normal_(net.tail.weight)
    k, n = 9, 2 * HALO_PX + 17
    base = torch.zeros(2, k, n, n)
    bumped = base.clone()
    bumped[:, 4, n // 2, n // 2] = 10.0
    with torch.no_grad():
        diff = (net(bumped) - net(base)).abs().amax(dim=0)
    rows, cols = torch.nonzero(diff > 0, as_tuple=True)
    reach = max((rows - n // 2).abs().max().item(), (cols - n // 2).abs().max().item())
    assert reach == HALO_PX


def test_progress_reports_a_rising_fraction_and_a_time_estimate():
    calls = []
    aggregate_focus_volume(sweep().stack, box_index(), epochs=3, seed=0, device="cpu",
                           progress=lambda f, eta: calls.append((f, eta)))
    assert len(calls) == 4
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and 0 < fractions[0] < 1 and calls[-1] == (1.0, 0.0)
    assert all(eta > 0 for _, eta in calls[:-1])


def test_process_wide_torch_settings_are_restored():
    before = torch.are_deterministic_algorithms_enabled()
    aggregate_focus_volume(sweep().stack, box_index(), epochs=1, seed=5, device="cpu")
    assert torch.are_deterministic_algorithms_enabled() == before


def test_pipeline_option_streaming_and_batch_agree_and_keep_the_box_confidence():
    fs = sweep()
    opts = dict(aggregation="afva", afva_epochs=2, afva_seed=0, afva_device="cpu")
    batch = shape_from_focus(fs.stack, fs.z_um, **opts)
    acc = FocusAccumulator(**opts)
    for image, z in zip(fs.stack, fs.z_um):
        acc.add(image, z)
    calls = []
    streamed = acc.result(progress=lambda f, eta: calls.append(f))
    assert len(calls) == 3
    np.testing.assert_array_equal(batch.index, streamed.index)
    np.testing.assert_array_equal(batch.depth_um, streamed.depth_um)
    box = shape_from_focus(fs.stack, fs.z_um)
    np.testing.assert_array_equal(batch.confidence, box.confidence)
    assert batch.options["aggregation"] == "afva" and box.aggregation == {}
    info = batch.aggregation
    assert info["method"] == "afva" and info["epochs"] == 2 and info["device"] == "cpu" and info["tiles"] == 1
    assert info["prior"]["command"].startswith("python bench/train_afva.py")
    prior = shape_from_focus(fs.stack, fs.z_um, aggregation="afva", afva_device="cpu")
    assert prior.aggregation["epochs"] == 0 and prior.aggregation["final_loss"] is None
    # The winner-take-all slice is the network's, not the box's: measured 36 % of the points differ.
    assert (prior.index != box.index).mean() > 0.2


def test_bad_arguments_are_named(tmp_path):
    fs = sweep()
    x0 = box_index()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    cases = [
        (dict(stack=fs.stack[0]), "stack must be 3-D"),
        (dict(stack=fs.stack[:2]), "at least 3 slices"),
        (dict(initial_index=x0[:-1]), "initial_index has shape"),
        (dict(initial_index=x0 + 100), "initial_index must be finite slice indices"),
        (dict(initial_index=x0.astype(str)), "initial_index must be numeric"),
        (dict(epochs=-1), "epochs must be an integer >= 0"),
        (dict(train_crop_px=4), "train_crop_px must be an integer >= 8"),
        (dict(tile_px=2.5), "tile_px must be an integer"),
        (dict(alpha=-1.0), "alpha must be >= 0"),
        (dict(learning_rate=0.0), "learning_rate must be positive"),
        (dict(device="tpu"), "device must be"),
        (dict(prior=tmp_path / "junk.pt"), "path '.*junk.pt' holds no AFVA prior"),
        (dict(prior=tmp_path / "missing.pt"), "path '.*missing.pt' holds no AFVA prior"),
    ]
    for change, message in cases:
        kwargs = dict(stack=fs.stack, initial_index=x0, epochs=1, device="cpu") | change
        with pytest.raises(ValueError, match=message):
            aggregate_focus_volume(kwargs.pop("stack"), kwargs.pop("initial_index"), **kwargs)


def test_bad_pipeline_options_are_named():
    fs = sweep()
    with pytest.raises(ValueError, match="aggregation must be one of"):
        shape_from_focus(fs.stack, fs.z_um, aggregation="median")
    with pytest.raises(ValueError, match="afva_epochs must be an integer >= 0"):
        FocusAccumulator(aggregation="afva", afva_epochs=-1)
    with pytest.raises(ValueError, match="afva_seed must be an integer"):
        FocusAccumulator(aggregation="afva", afva_seed=1.5)
    with pytest.raises(ValueError, match="device must be"):
        FocusAccumulator(aggregation="afva", afva_device="gpu0")


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is present here")
def test_cuda_asked_for_without_cuda_is_a_value_error():
    assert resolve_device("auto").type == "cpu"
    with pytest.raises(ValueError, match="CUDA is not available"):
        resolve_device("cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_and_cpu_give_the_same_depth():
    cpu = aggregated(3, 0)
    gpu = aggregate_focus_volume(sweep().stack, box_index(), epochs=3, seed=0, device="cuda")
    assert gpu.device.startswith("cuda")
    assert (gpu.volume.argmax(0) == cpu.volume.argmax(0)).mean() > 0.95
    prior_gpu = aggregate_focus_volume(sweep().stack, box_index(), device="cuda")
    # float32 convolutions in another order on the GPU: probabilities agree to ~1e-5 (100 eps32).
    np.testing.assert_allclose(prior_gpu.volume, aggregated().volume, atol=1e-4)
