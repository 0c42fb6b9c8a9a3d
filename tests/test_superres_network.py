"""The network method (processing.superres.network): classical registration + MAP fusion at x2, refined by a CNN.

Accuracy on held-out simulated bursts (images never used in training): PSNR with data range 1.0, 4 input pixels
of border cropped, as in tests/test_superres.py. Burst shifts and noise are offset by ``OMM3D_TEST_SEED``
(tests/conftest.py); the bounds come from the spread over bursts measured with the committed weights (inference
is deterministic).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from processing.superres import (RegistrationError, map_super_resolve, network_super_resolve, register,
                                 super_resolve)
from processing.superres.network import WEIGHTS_PATH, MapRefiner, load_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from superres_data import load_gray  # noqa: E402
from test_superres import aliased_burst, one_torch_thread, psnr  # noqa: E402, F401  (autouse fixture)

needs_weights = pytest.mark.skipif(not WEIGHTS_PATH.is_file(), reason="weights not trained yet")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def save_untrained(path: Path) -> Path:
    """A checkpoint of the untrained refiner (the identity: its last convolution starts at zero)."""
    model = MapRefiner()
    torch.save({"channels": model.channels, "n_blocks": model.n_blocks, "scale": 2, "n_frames": 4,
                "state_dict": model.state_dict(), "meta": {}}, path)
    return path


def test_refiner_starts_as_the_identity_and_runs_at_the_input_sampling():
    model = MapRefiner()
    seen = []
    model.head.register_forward_hook(lambda mod, inp, out: seen.append(tuple(inp[0].shape)) or None)
    estimate = torch.rand(2, 1, 40, 56, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(estimate, torch.tensor([0.3, 0.6]))
    assert torch.equal(out, estimate)  # zero-initialised tail: exactly the input
    # 2x2 output pixels folded into 4 channels, plus the PSF sigma channel, at half the output sampling.
    assert seen == [(2, 5, 20, 28)]


def test_network_is_the_classical_x2_estimate_refined(tmp_path, test_seed, record_property):
    """With the identity refiner the method returns the MAP estimate at x2 of the registered burst (and its bicubic
    resampling at x4): the network adds to the classical pipeline, it does not replace a part of it."""
    weights = save_untrained(tmp_path / "identity.pt")
    frames, _, _ = aliased_burst(load_gray("brick")[:128, :128], 2, 1 + test_seed, psf_sigma_px=0.5)
    dn = frames * 3000.0  # another intensity scale: the network's units are the frames' percentiles
    classical = map_super_resolve(dn, register(dn), 2, psf_sigma_px=0.5)
    out = network_super_resolve(dn, 2, psf_sigma_px=0.5, weights=weights)
    rms = float(np.sqrt(np.mean((out - classical) ** 2))) / 3000.0
    record_property("rms_rel_diff", rms)
    # The solver rescales its input to [0, 1] either way, so the two solves differ only by the float32 rounding of
    # the rescaling (eps32 1.2e-7 of the range), carried through 20 L-BFGS iterations: measured 1e-6..1.7e-5 of the
    # range RMS over bursts 1-4; the solve with PSF 0.3 instead of 0.5 px differs by 2.3e-2.
    assert out.shape == classical.shape and rms < 2e-4
    x4 = network_super_resolve(dn, 4, psf_sigma_px=0.5, weights=weights)
    resampled = cv2.resize(out, (4 * dn.shape[2], 4 * dn.shape[1]), interpolation=cv2.INTER_CUBIC)
    # The same computation twice in one process: equal up to float32 rounding of values ~3000 (eps32 * 3000 ~ 4e-4).
    assert x4.shape == resampled.shape and np.abs(x4 - resampled).max() < 1e-2

def test_missing_weights_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no network weights at .*nothere.pt"):
        load_model(tmp_path / "nothere.pt")


def test_network_refuses_bad_input():
    with pytest.raises(ValueError, match=r"frames must hold at least 2 frame\(s\), got 1"):
        super_resolve(np.zeros((1, 32, 32), np.float32), 2, method="network")
    with pytest.raises(ValueError, match="psf_sigma_px out of range, got -0.1"):
        network_super_resolve(np.zeros((2, 32, 32), np.float32), 2, psf_sigma_px=-0.1)
    # The classical registration comes first, so a frame of something else is refused by name (seed 000's network
    # fused any burst it was given).
    image = load_gray("brick")[:96, :96]
    noise = np.random.default_rng(0).random((96, 96), dtype=np.float32)
    with pytest.raises(RegistrationError, match=r"frames\[1\]: (phase-correlation peak|refinement did not converge)"):
        network_super_resolve([image, noise], 2)


@needs_weights
def test_weights_are_small_and_record_training():
    assert WEIGHTS_PATH.stat().st_size < 2**20
    meta = torch.load(WEIGHTS_PATH, map_location="cpu", weights_only=True)["meta"]
    assert meta["seed"] == 0 and meta["train_time_s"] < 3600 and meta["threads"] == 1


@needs_weights
@pytest.mark.parametrize("name", ["camera", "brick"])
def test_trained_network_x2_beats_bicubic_on_held_out_bursts(name, test_seed, record_property):
    # 192 x 192 px ground truth, bursts 1-8: camera +5.30..+5.84 dB, brick +5.46..+6.20 dB over bicubic. Against
    # the classical burst the network's gain depends on the scene: camera -1.46..+0.96 dB, brick +0.96..+2.56 (the
    # next test), moon -0.17..-0.98 (docs/superres.md). An untrained refiner is the classical estimate itself.
    frames, gt, _ = aliased_burst(load_gray(name)[:192, :192], 2, 1 + test_seed)
    net = psnr(gt, super_resolve(frames, 2, method="network"), 2)
    bicubic = psnr(gt, super_resolve(frames, 2, method="bicubic"), 2)
    record_property("network_minus_bicubic_db", net - bicubic)
    assert net > bicubic + 4.0, (net, bicubic)


@needs_weights
def test_trained_network_adds_to_the_classical_estimate_on_a_textured_scene(test_seed, record_property):
    """brick, held out: the CNN's correction is worth more than 0.5 dB over the MAP estimate it starts from."""
    frames, gt, _ = aliased_burst(load_gray("brick")[:192, :192], 2, 1 + test_seed)
    net = psnr(gt, super_resolve(frames, 2, method="network"), 2)
    classical = psnr(gt, super_resolve(frames, 2, method="classical"), 2)
    record_property("network_minus_classical_db", net - classical)
    assert net > classical + 0.5, (net, classical)  # bursts 1-8: +0.96..+2.56 dB


@needs_weights
def test_trained_network_x4_beats_the_classical_x2_solve_it_resamples_like(test_seed, record_property):
    """At x4 both resample a x2 result bicubically; the refined one is the better (brick, 96 x 96 px frames)."""
    frames, gt, _ = aliased_burst(load_gray("brick")[:384, :384], 4, 1 + test_seed)
    out = network_super_resolve(frames, 4)
    assert out.shape == (4 * frames.shape[1], 4 * frames.shape[2]) and out.dtype == np.float32
    net = psnr(gt, out, 4)
    bicubic = psnr(gt, super_resolve(frames, 4, method="bicubic"), 4)
    coarse = psnr(gt, super_resolve(frames, 4, method="classical", solve_scale=2), 4)
    record_property("network_minus_bicubic_db", net - bicubic)
    record_property("network_minus_classical_x2_solve_db", net - coarse)
    # Bursts 1-8: +5.34..+7.74 dB over bicubic, +0.26..+0.98 dB over the classical x2 solve resampled.
    assert net > bicubic + 4.0 and net > coarse + 0.1, (net, bicubic, coarse)


@needs_weights
def test_output_keeps_intensity_scale(test_seed, record_property):
    frames, _, _ = aliased_burst(load_gray("moon")[:128, :128], 2, 1 + test_seed)
    dn = (frames * 3000).astype(np.uint16)
    out = super_resolve(dn, 2, method="network")
    record_property("mean_ratio_minus_1", float(out.mean()) / float(dn.mean()) - 1)
    # Output left in the network's units (frame 0's percentiles to [0, 1]) is off by a factor ~3000; the mean of a
    # x2 estimate of the same scene differs from the frames' by the border and the noise, well under 2 %.
    assert abs(float(out.mean()) / float(dn.mean()) - 1) < 0.02


@needs_cuda
def test_network_on_cuda_matches_the_cpu(test_seed):
    """The CUDA path (MAP solver in torch's operations, the CNN in cuDNN) gives the CPU's result."""
    frames, _, _ = aliased_burst(load_gray("brick")[:128, :128], 2, 1 + test_seed)
    cpu = network_super_resolve(frames, 2, device="cpu")
    gpu = network_super_resolve(frames, 2, device="cuda")
    # Other summation orders in float32 (CUDA's reductions; cuDNN's convolutions, TF32 by torch's default) carried
    # through 20 L-BFGS iterations: the solver's compiled and torch forms on the CPU already differ by up to 6e-3 of
    # the range, RMS 3e-4 (docs/superres.md, the kernels' commit). Held to 1e-2 max and 1e-3 RMS of [0, 1].
    assert np.abs(cpu - gpu).max() < 1e-2 and float(np.sqrt(np.mean((cpu - gpu) ** 2))) < 1e-3
