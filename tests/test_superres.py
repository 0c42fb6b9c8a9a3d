"""Registration, forward model, bicubic and classical super-resolution (processing.superres), on simulated bursts.

Bursts: the simulator's focus-stack renderer with machine vibration (registration accuracy at its default sensor
noise), and the forward model + the simulator's sensor for aliased bursts of held-out images (super-resolution).
PSNR convention: data range 1.0 (irradiance), a border of 4 input pixels cropped.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from drivers.sim import render_focus_stack, surfaces
from processing.superres import RegistrationError, degrade, map_super_resolve, register, shift_and_add, super_resolve
from processing.superres.classical import _EPS, _btv_add, _btv_torch, _lbfgs, _SeparableOperator

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from superres_data import load_gray, make_burst, texture  # noqa: E402

CROP_PX = 4


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    # On a shared 2-core machine OpenMP threads spin against other processes: small FFTs run ~50x slower.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def psnr(ref: np.ndarray, est: np.ndarray, scale: int) -> float:
    c = CROP_PX * scale
    err = ref[c:-c, c:-c].astype(np.float64) - est[c:-c, c:-c]
    return float(10 * np.log10(1.0 / np.mean(err**2)))


def aliased_burst(image: np.ndarray, scale: int, seed: int, n: int = 4, psf_sigma_px: float = 0.3):
    """``n`` frames of ``image`` at random sub-pixel shifts (frame 0 unshifted) and noise, both from ``seed``."""
    rng = np.random.default_rng(seed)
    shifts = rng.uniform(-1.0, 1.0, (n, 2))
    shifts[0] = 0.0
    frames, gt = make_burst(image, shifts, scale, psf_sigma_px, rng)
    return frames, gt, shifts


# ---------------------------------------------------------------- forward model


def test_forward_model_is_area_average_and_exact_shift(record_property):
    hr = load_gray("camera")[:128, :128]
    lr = degrade(hr, [[0.0, 0.0], [1.0, 0.0], [0.0, -2.0]], 2, psf_sigma_px=0.0, margin_px=4)
    area = cv2.resize(hr, (64, 64), interpolation=cv2.INTER_AREA)
    record_property("area_max_err", float(np.abs(lr[0] - area[4:-4, 4:-4]).max()))
    # Values in [0, 1]: the Fourier shift's float32 rounding is a few eps32 (1.2e-7); a wrong shift or a missed
    # pixel of the area average errs by the image's contrast, ~0.1. 1e-5 is ~80 eps32.
    assert np.abs(lr[0] - area[4:-4, 4:-4]).max() < 1e-5
    # +dx moves the content to larger x; dy = -2 moves it up.
    assert np.abs(lr[1] - np.roll(area, 1, axis=1)[4:-4, 4:-4]).max() < 1e-5
    assert np.abs(lr[2] - np.roll(area, -2, axis=0)[4:-4, 4:-4]).max() < 1e-5


def test_forward_model_half_pixel_shift_at_x2_is_one_output_pixel(test_seed):
    hr = texture(3 + test_seed, 128)
    lr = degrade(hr, [[0.5, 0.0]], 2, psf_sigma_px=0.4, margin_px=5)
    ref = degrade(np.roll(hr, 1, axis=1), [[0.0, 0.0]], 2, psf_sigma_px=0.4, margin_px=5)
    assert np.abs(lr - ref).max() < 1e-5  # as above: float32 rounding of values in [0, 1]


@pytest.mark.parametrize("jit", [True, False], ids=["compiled", "torch"])
@pytest.mark.parametrize(("scale", "psf_sigma_px"), [(2, 0.3), (2, 0.6), (3, 0.3), (3, 0.6), (4, 0.3), (4, 0.0)])
def test_solver_operator_is_the_forward_model_and_its_adjoint(scale, psf_sigma_px, jit, test_seed, record_property):
    """The classical solver's spatial kernels reproduce the Fourier forward model; its adjoint is the transpose.

    Both implementations: the compiled CPU kernels and torch's operations (the CUDA path, here on the CPU).
    """
    # At seed 0 these offsets give row kernels whose length is not a multiple of the scale at (2, 0.6), (3, *).
    rng = np.random.default_rng(2 + test_seed)
    shifts = rng.uniform(-1.5, 1.5, (3, 2))
    shifts[0] = 0.0
    rows, cols = 24, 36
    op = _SeparableOperator(shifts, scale, psf_sigma_px, rows, cols, torch.device("cpu"), jit=jit)
    m = op.margin
    hr = texture(2 + test_seed, 320)[:(rows + 2 * m) * scale, :(cols + 2 * m) * scale]
    ref = degrade(hr, shifts, scale, psf_sigma_px, margin_px=m)
    got = op.forward(torch.from_numpy(hr)).numpy().transpose(1, 0, 2)
    assert got.shape == ref.shape == (3, rows, cols)
    record_property("operator_max_err", float(np.abs(got - ref).max()))
    assert np.abs(got - ref).max() < 1e-3  # the kernels' cut tails; 8-bit quantisation is 4e-3
    generator = torch.Generator().manual_seed(test_seed)
    x = torch.randn(hr.shape, dtype=torch.float64, generator=generator)
    r = torch.randn(rows, 3, cols, dtype=torch.float64, generator=generator)
    op.wy, op.wx = op.wy.double(), op.wx.double()
    # <Ax, r> = <x, A^T r> in float64: two sums of ~3000 products of N(0, 1) terms (|sum| ~ 50 against a rounding
    # of ~1e-14); a wrong transpose (a flipped or shifted kernel) differs by the sum's own size.
    assert float((op.forward(x) * r).sum()) == pytest.approx(float((x * op.adjoint(r)).sum()), rel=1e-9)



def test_solver_prior_compiled_matches_torch_and_its_gradient(test_seed, record_property):
    """The bilateral-TV prior's compiled kernel: value and gradient as torch's form; the gradient is the value's."""
    rng = np.random.default_rng(30 + test_seed)
    x = texture(30 + test_seed, 96)[:61, :83].astype(np.float64)  # odd sides: borders of every offset
    x += rng.normal(0.0, 0.01, x.shape)  # differences near eps too, where Charbonnier bends
    drs, dcs = (a.ravel() for a in np.mgrid[-2:3, -2:3])
    drs, dcs = (np.delete(a, 12) for a in (drs, dcs))
    weights = 0.05 * 0.7 ** (np.abs(drs) + np.abs(dcs)) / x.size
    grad = np.zeros_like(x)
    value = _btv_add(x, drs, dcs, weights, _EPS, grad)
    ref_grad = torch.zeros(x.shape, dtype=torch.float64)
    ref = float(_btv_torch(torch.from_numpy(x), drs, dcs, weights, ref_grad, torch.empty(2, x.size,
                                                                                          dtype=torch.float64)))
    record_property("prior_rel_err", abs(value - ref) / ref)
    # float64 throughout except the kernel's float32 weights and eps^2 (relative rounding 6e-8): value and gradient
    # held to 1e-6 of their size, ~16 of those roundings; a missed border pair or a wrong weight changes the value
    # by >= 1e-3 of itself.
    assert value == pytest.approx(ref, rel=1e-6)
    assert np.abs(grad - ref_grad.numpy()).max() < 1e-6 * np.abs(grad).max()
    # Central difference along a random direction: measured 0.6-1.1e-7 relative at seeds 30-32 (truncation, h^2:
    # 0.7-0.9e-5 at h = 1e-5); a gradient that missed a border pair or the value's half is off by >= 1e-3.
    direction = rng.normal(size=x.shape)
    h = 1e-6
    plus = _btv_add(x + h * direction, drs, dcs, weights, _EPS, np.zeros_like(x))
    minus = _btv_add(x - h * direction, drs, dcs, weights, _EPS, np.zeros_like(x))
    assert (plus - minus) / (2 * h) == pytest.approx(float((grad * direction).sum()), rel=1e-5)

def test_solver_lbfgs_reaches_the_minimum_of_an_ill_conditioned_quadratic(test_seed, record_property):
    """The solver's L-BFGS (gram-matrix two-loop recursion, Armijo backtracking), compiled and in torch's operations.

    ``f(x) = 1/2 sum a_i (x_i - b_i)^2`` with curvatures a_i in [1, 100]: the minimum is ``b``. Measured after 60
    iterations: 2.0-2.7e-4 from it at seeds 0-2 (torch's own L-BFGS, history 5, strong Wolfe, on such a problem:
    4.7e-4 after 60 iterations and 67 evaluations); steepest descent contracts by at most (100 - 1) / (100 + 1) per
    step, 0.3 in 60, so a broken recursion stays ~1 away.
    """
    rng = np.random.default_rng(40 + test_seed)
    a = torch.from_numpy(rng.uniform(1.0, 100.0, 3001).astype(np.float32))
    b = torch.from_numpy(rng.normal(size=3001).astype(np.float32))

    def objective(x):
        r = x - b
        return 0.5 * float((a * r * r).sum()), a * r

    results = []
    for jit in (True, False):
        x = torch.zeros(3001)
        evaluations = _lbfgs(objective, x, 60, jit=jit)
        results.append(x)
        record_property(f"error_{'compiled' if jit else 'torch'}", float((x - b).abs().max()))
        # 60 iterations and the first evaluation; a few backtracking steps at most (measured: 65).
        assert 61 <= evaluations <= 70
        assert float((x - b).abs().max()) < 2e-3
    # The two forms sum in different orders (float32, eps 1.2e-7 at values ~1) through 60 dependent iterations:
    # measured 2e-5 apart on a non-quadratic objective; 1e-3 is half the distance to the minimum allowed above.
    assert float((results[0] - results[1]).abs().max()) < 1e-3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_solver_on_cuda_matches_the_cpu(test_seed):
    """The CUDA path (operator, prior and L-BFGS in torch's operations) solves the problem the compiled CPU path
    solves."""
    frames, _, shifts = aliased_burst(load_gray("brick")[:128, :128], 4, 1 + test_seed)
    cpu = map_super_resolve(frames, shifts, 4, device="cpu")
    gpu = map_super_resolve(frames, shifts, 4, device="cuda")
    # float32 sums in other orders through 20 iterations: the compiled and torch forms on the CPU differ by up to
    # 6e-3 of the range, RMS 3e-4 (docs/superres.md); held to 1e-2 max and 1e-3 RMS of [0, 1].
    assert np.abs(cpu - gpu).max() < 1e-2 and float(np.sqrt(np.mean((cpu - gpu) ** 2))) < 1e-3


def test_forward_model_rejects_bad_input():
    with pytest.raises(ValueError, match="multiple of scale"):
        degrade(np.zeros((33, 32)), [[0, 0]], 2)
    with pytest.raises(ValueError, match=r"shifts_px must have shape \(K, 2\)"):
        degrade(np.zeros((32, 32)), [0, 0], 2)
    with pytest.raises(ValueError, match="psf_sigma_px"):
        degrade(np.zeros((32, 32)), [[0, 0]], 2, psf_sigma_px=-1.0)


# ---------------------------------------------------------------- registration


def test_register_reaches_goal_on_simulator_bursts(test_seed, record_property):
    """<= 0.02 px RMS per axis on the simulator's vibrating focus stack at its default sensor noise."""
    errors = []
    for seed in range(3 * test_seed, 3 * test_seed + 3):
        surface = surfaces.tilted_plane((160, 160), 0.69, slope_x=0.0, texture_seed=test_seed)
        fs = render_focus_stack(surface, np.zeros(4), vibration_rms_px=1.0, seed=seed)
        true = fs.offsets_px - fs.offsets_px[0]
        est = register(fs.stack)
        assert est.shape == (4, 2) and np.all(est[0] == 0)
        errors.append(est[1:] - true[1:])
    rms = float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))
    record_property("register_rms_px", rms)
    assert rms <= 0.02, rms  # the goal; seeds 0-4 measure 0.0010-0.0032 px


def test_register_beats_phase_correlation_on_aliased_bursts(test_seed, record_property):
    """Phase correlation alone is biased by ~0.1 px here; the refinement takes it below 0.02 px."""
    est_err, pc_err = [], []
    for name in ("camera", "brick"):
        frames, _, shifts = aliased_burst(load_gray(name)[:256, :256], 4, seed=2 + test_seed)
        est_err.append(register(frames)[1:] - shifts[1:])
        window = cv2.createHanningWindow(frames.shape[:0:-1], cv2.CV_32F)
        pc = [cv2.phaseCorrelate(frames[0], f, window)[0] for f in frames[1:]]
        pc_err.append(np.array(pc) - shifts[1:])
    rms = float(np.sqrt(np.mean(np.concatenate(est_err) ** 2)))
    rms_pc = float(np.sqrt(np.mean(np.concatenate(pc_err) ** 2)))
    record_property("register_rms_px", rms)
    record_property("phase_correlation_rms_px", rms_pc)
    # Seeds 0-4: 0.0024-0.0047 px against phase correlation's 0.071-0.092 px (15-38x).
    assert rms <= 0.02, rms
    assert rms_pc > 3 * rms, (rms_pc, rms)


def test_register_raises_for_offsets_beyond_limit(test_seed):
    image = texture(5 + test_seed, 128)
    moved = np.roll(image, 12, axis=1)
    with pytest.raises(RegistrationError, match=r"frames\[1\].*exceeds max_shift_px=8"):
        register([image, moved], max_shift_px=8)


def test_register_raises_for_unrelated_frame(test_seed):
    rng = np.random.default_rng(test_seed)
    image = texture(5 + test_seed, 128)
    with pytest.raises(RegistrationError, match=r"frames\[2\]: (phase-correlation peak|refinement did not converge)"):
        register([image, np.roll(image, 1, axis=0), rng.random((128, 128), dtype=np.float32)])


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        ([np.zeros((64, 64), np.uint8)], r"frames must hold at least 2 frame\(s\), got 1"),
        ([np.zeros((64, 64)), np.zeros((64, 60))], r"frames\[1\] has shape \(64, 60\), frames\[0\] has \(64, 64\)"),
        ([np.zeros((64, 64), np.uint8), np.zeros((64, 64), np.uint16)], "frames mixes dtypes"),
        ([np.zeros((64, 64)), np.full((64, 64), np.nan)], r"frames\[1\] holds NaN"),
        ([np.zeros((64, 64, 3)), np.zeros((64, 64, 3))], r"frames\[0\] must be a 2-D grayscale frame"),
        ([np.zeros((8, 8)), np.zeros((8, 8))], "at least 16x16"),
    ],
)
def test_register_rejects_bad_bursts(frames, message):
    with pytest.raises(ValueError, match=message):
        register(frames)


# ---------------------------------------------------------------- super-resolution


def test_super_resolve_rejects_bad_arguments():
    frames = np.zeros((4, 32, 32), np.float32)
    with pytest.raises(ValueError, match="method must be one of"):
        super_resolve(frames, 2, method="lanczos")
    with pytest.raises(ValueError, match="scale must be an integer from 2 to 8, got 1.5"):
        super_resolve(frames, 1.5)
    with pytest.raises(ValueError, match=r"frames must hold at least 2 frame\(s\), got 1"):
        super_resolve(frames[:1], 2, method="classical")
    with pytest.raises(ValueError, match=r"shifts_px must have shape \(4, 2\)"):
        map_super_resolve(frames, np.zeros((3, 2)), 2)
    with pytest.raises(ValueError, match="data_norm must be 'l1' or 'l2'"):
        map_super_resolve(frames, np.zeros((4, 2)), 2, data_norm="huber")


def test_bicubic_keeps_intensity_scale_and_geometry(test_seed, record_property):
    frames, gt, _ = aliased_burst(texture(7 + test_seed, 256), 2, 1 + test_seed)
    dn = np.clip(frames * 4095, 0, 4095).astype(np.uint16)
    out = super_resolve(dn, 2, method="bicubic")
    assert out.dtype == np.float32 and out.shape == (2 * dn.shape[1], 2 * dn.shape[2])
    c = CROP_PX * 2
    inner = (slice(c, -c), slice(c, -c))
    scale = float(out[inner].mean() / 4095 / gt[inner].mean())
    # Geometry: the output matches the truth better where it is than one output pixel to either side.
    shifted = max(psnr(np.roll(gt, shift, axis), out / 4095, 2) for shift in (-1, 1) for axis in (0, 1))
    record_property("bicubic_psnr_db", psnr(gt, out / 4095, 2))
    record_property("psnr_over_shifted_db", psnr(gt, out / 4095, 2) - shifted)
    record_property("mean_ratio_minus_1", scale - 1)
    # The PSNR itself depends on the texture's feature scale (1.5-6 px by seed: 19.6-34.5 dB over seeds 0-4, the
    # fine ones aliased at x2), so it is not what is checked. Intensity: the mean over the inner region equals the
    # truth's up to the noise and the interpolation's over/undershoot; a result left in DN/4095 or DN/255 is off by
    # a factor (seeds 0-4: within 0.06 %). Geometry: the unshifted truth is 4.0-11.5 dB closer than the shifted one
    # over seeds 0-4; an output grid slipped by a pixel would be closer to a shifted truth.
    assert abs(scale - 1) < 0.01
    assert psnr(gt, out / 4095, 2) > shifted + 1.0


def test_shift_and_add_places_samples_on_output_grid(test_seed):
    hr = texture(4 + test_seed, 192)
    shifts = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5]])
    lr = degrade(hr, shifts, 2, psf_sigma_px=0.0, margin_px=4)
    sa = shift_and_add(lr, shifts, 2)
    # Half-pixel offsets at x2 fill every output pixel n exactly once, with the 2x2 box mean of hr[n-1 .. n]
    # (output pixel n of the frames is hr pixel n + 8 after the 4-px margin).
    box = (hr + np.roll(hr, 1, 0) + np.roll(hr, 1, 1) + np.roll(hr, (1, 1), (0, 1))) / 4
    assert np.abs(sa - box[8:-8, 8:-8]).max() < 1e-5  # float32 rounding of values in [0, 1], as above


@pytest.mark.parametrize("name", ["camera", "brick"])
def test_classical_x2_beats_bicubic_and_its_single_frame_run(name, test_seed, record_property):
    frames, gt, shifts = aliased_burst(load_gray(name)[:192, :192], 2, 1 + test_seed)
    bicubic = psnr(gt, super_resolve(frames, 2, method="bicubic"), 2)
    classical = psnr(gt, super_resolve(frames, 2, method="classical"), 2)
    single = psnr(gt, map_super_resolve(frames[:1], shifts[:1], 2), 2)
    record_property("classical_minus_bicubic_db", classical - bicubic)
    record_property("classical_minus_single_db", classical - single)
    # Seeds 0-4: over bicubic +4.4..+6.3 dB (camera), +2.9..+4.9 dB (brick); over the single-frame MAP run
    # +4.7..+6.6 and +2.0..+4.0 dB. The shifts' spread sets the gain (seed 4's shifts give the least); a solver
    # that ignored the other frames gains nothing over its single-frame run.
    assert classical > bicubic + 2.0, (classical, bicubic)
    assert classical > single + 1.5, (classical, single)


def test_classical_x4_shape_and_gain(test_seed, record_property):
    frames, gt, _ = aliased_burst(load_gray("camera")[:256, :256], 4, 1 + test_seed)
    out = super_resolve(frames, 4, method="classical")
    record_property("classical_minus_bicubic_db",
                    psnr(gt, out, 4) - psnr(gt, super_resolve(frames, 4, method="bicubic"), 4))
    assert out.shape == (4 * frames.shape[1], 4 * frames.shape[2]) and out.dtype == np.float32
    assert psnr(gt, out, 4) > psnr(gt, super_resolve(frames, 4, method="bicubic"), 4) + 2.0  # seeds 0-4: +3.8..+4.4


@pytest.mark.parametrize("name", ["camera", "brick"])
def test_classical_x4_solved_at_x2_keeps_most_of_the_gain(name, test_seed, record_property):
    """4 frames hold ~2x the samples per axis: the x2 solve, resampled, is within 1 dB of the x4 solve."""
    frames, gt, shifts = aliased_burst(load_gray(name)[:256, :256], 4, 1 + test_seed)
    full = psnr(gt, map_super_resolve(frames, shifts, 4), 4)
    coarse = map_super_resolve(frames, shifts, 4, solve_scale=2)
    bicubic = psnr(gt, super_resolve(frames, 4, method="bicubic"), 4)
    kept = (psnr(gt, coarse, 4) - bicubic) / (full - bicubic)
    record_property("x4_minus_x2solve_db", full - psnr(gt, coarse, 4))
    record_property("x2solve_minus_bicubic_db", psnr(gt, coarse, 4) - bicubic)
    record_property("x2solve_gain_kept", kept)
    assert coarse.shape == (4 * frames.shape[1], 4 * frames.shape[2]) and coarse.dtype == np.float32
    # Seeds 0-4: the x2 solve is 0.23-0.89 dB below the x4 solve and keeps 83-95 % of its gain over bicubic (the
    # shifts' spread sets both: seed 4's are the least diverse). The share is the claim; as a fixed dB margin it
    # would depend on the scene. A resampling that lost the x2 solve's detail keeps about none of the gain.
    assert psnr(gt, coarse, 4) < full and kept > 0.75, (psnr(gt, coarse, 4), full, kept)
    assert psnr(gt, coarse, 4) > bicubic + 2.0  # seeds 0-4: +3.4..+7.6 dB
    through_entry = super_resolve(frames, 4, method="classical", solve_scale=2)
    # The same computation in the same process and thread count: identical but for float32 rounding at most
    # (values in [0, 1], eps32 1.2e-7); taking the true shifts instead of the registered ones differs by ~1e-3.
    assert np.abs(through_entry - map_super_resolve(frames, register(frames), 4, solve_scale=2)).max() < 1e-6
    with pytest.raises(ValueError, match="solve_scale must be an integer from 2 to scale=4, got 8"):
        map_super_resolve(frames, shifts, 4, solve_scale=8)
