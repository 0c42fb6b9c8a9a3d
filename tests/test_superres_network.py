"""Seed 000's multi-frame network (processing.superres.network): layout, alignment convention, trained weights.

Accuracy on held-out simulated bursts (images never used in training): PSNR with data range 1.0, 4 input pixels
of border cropped, as in tests/test_superres.py.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from processing.superres import network_super_resolve, register, super_resolve
from processing.superres.network import WEIGHTS_PATH, MultiFrameSR, ResBlock, load_model, theta_from_shifts

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from superres_data import load_gray  # noqa: E402
from test_superres import aliased_burst, one_torch_thread, psnr  # noqa: E402, F401  (autouse fixture)


def test_layout_follows_seed_000():
    model = MultiFrameSR()
    for branch in (model.single, model.auxiliary, model.post[0]):
        assert sum(isinstance(m, ResBlock) for m in branch) == 2
    convs = [m for m in model.modules() if isinstance(m, nn.Conv2d)]
    assert all(c.kernel_size == (3, 3) for c in convs)
    reg_acts = {type(m) for m in model.registration.modules() if not list(m.children())} - {nn.Conv2d, nn.Linear,
                                                                                           nn.MaxPool2d, nn.Flatten}
    assert reg_acts == {nn.ReLU, nn.Tanh}
    branch_acts = {type(m) for b in (model.single, model.auxiliary, model.post) for m in b.modules()
                   if isinstance(m, (nn.ReLU, nn.LeakyReLU, nn.Tanh))}
    assert branch_acts == {nn.LeakyReLU}
    seen = []
    model.registration.features.register_forward_hook(lambda mod, inp, out: seen.append(inp[0].shape[-2:]) or None)
    out, theta = model(torch.rand(1, 4, 40, 56), 2)
    assert out.shape == (1, 1, 80, 112) and theta.shape == (1, 3, 2)
    assert all(tuple(s) == (64, 64) for s in seen)


def test_alignment_uses_offset_convention_of_register():
    """With theta from the true offsets, the aligned auxiliary frames match the base frame."""
    frames, _, shifts = aliased_burst(load_gray("brick")[:256, :256], 2, n=2)
    x = torch.from_numpy(frames)[None]
    model = MultiFrameSR()
    theta = theta_from_shifts(torch.from_numpy(shifts[1:]).float(), frames.shape[1:])
    model.translations = lambda f: theta[None]
    aligned = {}
    model.auxiliary.register_forward_hook(lambda mod, inp, out: aligned.update(up=inp[0]) or None)
    with torch.no_grad():
        up_base = torch.nn.functional.interpolate(x[:, :1], scale_factor=2, mode="bilinear")
        model(x, 2)
    inner = (slice(8, -8), slice(8, -8))
    err_aligned = (aligned["up"][0, 0] - up_base[0, 0])[inner].abs().mean()
    err_raw = (torch.nn.functional.interpolate(x[:, 1:], scale_factor=2, mode="bilinear")[0, 0]
               - up_base[0, 0])[inner].abs().mean()
    assert err_aligned < 0.5 * err_raw


def test_missing_weights_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="no network weights at .*nothere.pt"):
        load_model(tmp_path / "nothere.pt")


def test_network_needs_two_frames():
    with pytest.raises(ValueError, match=r"frames must hold at least 2 frame\(s\), got 1"):
        super_resolve(np.zeros((1, 32, 32), np.float32), 2, method="network")


needs_weights = pytest.mark.skipif(not WEIGHTS_PATH.is_file(), reason="weights not trained yet")


@needs_weights
def test_weights_are_small_and_record_training():
    assert WEIGHTS_PATH.stat().st_size < 10 * 2**20
    meta = torch.load(WEIGHTS_PATH, map_location="cpu", weights_only=True)["meta"]
    assert meta["seed"] == 0 and meta["train_time_s"] < 3600


@needs_weights
@pytest.mark.parametrize("name", ["camera", "brick"])
def test_trained_network_x2_beats_bicubic_on_held_out_bursts(name):
    frames, gt, _ = aliased_burst(load_gray(name)[:192, :192], 2)
    net = psnr(gt, super_resolve(frames, 2, method="network"), 2)
    bicubic = psnr(gt, super_resolve(frames, 2, method="bicubic"), 2)
    assert net > bicubic + 1.0, (net, bicubic)


@needs_weights
def test_trained_network_at_x4_cascades_and_beats_bicubic_where_the_seeds_front_does_not():
    frames, gt, _ = aliased_burst(load_gray("camera")[:256, :256], 4)
    bicubic = psnr(gt, super_resolve(frames, 4, method="bicubic"), 4)
    out = network_super_resolve(frames, 4)
    assert out.shape == (4 * frames.shape[1], 4 * frames.shape[2]) and out.dtype == np.float32
    assert psnr(gt, out, 4) > bicubic + 1.0
    # Measured, not hidden: the x2 weights through the seed's bilinear front at x4 fall below bicubic.
    assert psnr(gt, network_super_resolve(frames, 4, front="bilinear"), 4) < bicubic


def test_unknown_front_is_refused():
    with pytest.raises(ValueError, match=r"front must be one of \('cascade', 'bilinear'\), got 'nearest'"):
        network_super_resolve(np.zeros((2, 32, 32), np.float32), 4, front="nearest")


@needs_weights
def test_registration_branch_predicts_offsets():
    frames, _, shifts = aliased_burst(load_gray("camera")[:192, :192], 2, seed=3)
    model = load_model()
    with torch.no_grad():
        theta = model.translations(torch.from_numpy(frames)[None])[0]
    h, w = frames.shape[1:]
    pred = theta.numpy() * np.array([w / 2, h / 2])
    err = float(np.sqrt(np.mean((pred - shifts[1:]) ** 2)))
    classical = float(np.sqrt(np.mean((register(frames)[1:] - shifts[1:]) ** 2)))
    assert err < 0.5 and classical < err, (err, classical)


@needs_weights
def test_large_frames_are_registered_patch_by_patch():
    """Frames ~8x the 32-px training patches: the registration network, run per patch, still finds the offsets.

    Run on whole 246-px frames it erred by 1-2 px and the output fell 10 dB below bicubic (docs/superres.md).
    """
    frames, gt, shifts = aliased_burst(load_gray("brick")[:512, :512], 2)
    model = load_model()
    assert model.reg_patch_px == 32
    with torch.no_grad():
        theta = model.translations(torch.from_numpy(frames)[None])[0]
    h, w = frames.shape[1:]
    err = float(np.sqrt(np.mean((theta.numpy() * np.array([w / 2, h / 2]) - shifts[1:]) ** 2)))
    assert err < 0.3, err
    net = psnr(gt, super_resolve(frames, 2, method="network"), 2)
    assert net > psnr(gt, super_resolve(frames, 2, method="bicubic"), 2) + 1.0


@needs_weights
def test_output_keeps_intensity_scale():
    frames, _, _ = aliased_burst(load_gray("moon")[:128, :128], 2)
    dn = (frames * 3000).astype(np.uint16)
    out = super_resolve(dn, 2, method="network")
    assert abs(float(out.mean()) / float(dn.mean()) - 1) < 0.02
