"""Super-resolution benchmark: registration accuracy, PSNR/SSIM of each method on held-out bursts, speed.

Run: ``.venv/bin/python bench/bench_superres.py``; writes the "Super-resolution" section of docs/benchmarks.md
(``--no-write`` prints only). Threads: torch and OpenCV limited to ``--threads`` (default 2, this machine's cores).
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from unittest import mock

import cv2
import numpy as np
import torch
from skimage.metrics import structural_similarity

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from benchdoc import publish  # noqa: E402
from superres_data import make_burst, sources  # noqa: E402

from drivers.sim import MicroscopeOptics, SensorModel, Vibration, render_focus_stack, surfaces  # noqa: E402
from drivers.sim.mla import MlaOptics  # noqa: E402
from processing.lightfield import MlaGeometry, calibrate_grid, correct_frame, depth_from_light_field  # noqa: E402
from processing.superres import classical  # noqa: E402
from processing.superres import map_super_resolve, network_super_resolve, register, super_resolve  # noqa: E402
from processing.superres.network import WEIGHTS_PATH  # noqa: E402

CROP_PX = 4  # input pixels cropped from every side before PSNR/SSIM


def metrics(gt: np.ndarray, est: np.ndarray, scale: int) -> tuple[float, float]:
    c = CROP_PX * scale
    g, e = gt[c:-c, c:-c].astype(np.float64), np.clip(est[c:-c, c:-c], 0.0, 1.0).astype(np.float64)
    return float(10 * np.log10(1.0 / np.mean((g - e) ** 2))), float(structural_similarity(g, e, data_range=1.0))


def vibration_shifts(seed: int, rms_px: float = 1.0, n: int = 4) -> np.ndarray:
    off = Vibration(rms_px, seed=seed).offsets_px(np.arange(n) * 0.01)
    return off - off[0]


def registration_rows(n_bursts: int) -> list[str]:
    rows = []
    for rms in (0.5, 1.0, 2.0):
        err, err_pc = [], []
        for seed in range(n_bursts):
            fs = render_focus_stack(surfaces.tilted_plane((192, 192), 0.69, slope_x=0.0), np.zeros(4),
                                    vibration_rms_px=rms, seed=seed)
            true = (fs.offsets_px - fs.offsets_px[0])[1:]
            frames = fs.stack.astype(np.float32)
            window = cv2.createHanningWindow((192, 192), cv2.CV_32F)
            err_pc.append(np.array([cv2.phaseCorrelate(frames[0], f, window)[0] for f in frames[1:]]) - true)
            err.append(register(fs.stack)[1:] - true)
        rms_pc = np.sqrt(np.mean(np.concatenate(err_pc) ** 2))
        rms_reg = np.sqrt(np.mean(np.concatenate(err) ** 2))
        rows.append(f"| {rms:.1f} | {n_bursts} x 3 | {rms_pc:.4f} | {rms_reg:.4f} |")
    return rows


def quality_rows(scale: int, psf_sigma_px: float, have_net: bool) -> tuple[list[str], dict]:
    """Table rows per held-out image and the mean; the dict maps each method (column) to its mean PSNR/SSIM."""
    rows, sums = [], {}
    for i, (name, image) in enumerate(sources(heldout=True)):
        hr = image[:512, :512]
        rng = np.random.default_rng(100 + i)
        shifts = vibration_shifts(100 + i)
        frames, gt = make_burst(hr, shifts, scale, psf_sigma_px, rng)
        est = register(frames)
        results = {
            "bicubic (frame 0)": super_resolve(frames, scale, method="bicubic"),
            "classical, 1 frame": map_super_resolve(frames[:1], est[:1], scale, psf_sigma_px=psf_sigma_px),
            "classical, 4 frames": map_super_resolve(frames, est, scale, psf_sigma_px=psf_sigma_px),
        }
        if scale > 2:
            results["classical, 4 frames, solved at x2 + bicubic"] = map_super_resolve(
                frames, est, scale, psf_sigma_px=psf_sigma_px, solve_scale=2)
        if have_net:
            results["network: MAP x2 + CNN" + (" + bicubic" if scale > 2 else "")] = network_super_resolve(
                frames, scale, psf_sigma_px=psf_sigma_px)
        cells = []
        for method, out in results.items():
            p, s = metrics(gt, out, scale)
            sums.setdefault(method, []).append((p, s))
            cells.append(f"{p:.2f} / {s:.3f}")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    mean = {m: (statistics.mean(v[0] for v in vals), statistics.mean(v[1] for v in vals)) for m, vals in sums.items()}
    rows.append("| **mean** | " + " | ".join(f"**{p:.2f} / {s:.3f}**" for p, s in mean.values()) + " |")
    return rows, mean


def timed(fn, repeat: int) -> tuple[float, float]:
    """Median wall and process-CPU seconds: on a shared machine the CPU time is the steadier figure."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def torch_lbfgs(objective, x: torch.Tensor, n_iter: int, history: int = 5, jit: bool = True) -> None:
    """The solver's minimisation as it was before issue 16's own L-BFGS: torch's, strong Wolfe, history 5."""
    x.requires_grad_(True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=n_iter, history_size=history, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-9, tolerance_change=1e-12)

    def closure() -> torch.Tensor:
        with torch.no_grad():
            loss, x.grad = objective(x)
        return loss

    opt.step(closure)
    x.requires_grad_(False)


def speed_rows(have_net: bool, repeat: int) -> list[str]:
    hr = sources(heldout=True)[0][1]
    hr = cv2.resize(hr, (2048 + 64, 2048 + 64), interpolation=cv2.INTER_CUBIC)
    frames, _ = make_burst(hr, vibration_shifts(7), 4, 0.3, np.random.default_rng(7))
    frames = frames[:, :512, :512]
    def torch_operations():
        """The same solve through torch's operations (the CUDA path; the CPU code before issue 16)."""
        with mock.patch.object(classical, "_SeparableOperator",
                               functools.partial(classical._SeparableOperator, jit=False)):
            return super_resolve(frames, 4, method="classical")

    def previous_lbfgs():
        with mock.patch.object(classical, "_lbfgs", torch_lbfgs):
            return super_resolve(frames, 4, method="classical")

    map_super_resolve(frames[:, :64, :64], np.zeros((4, 2)), 4)  # the compiled kernels: load (or build) the cache
    cases = [("bicubic (frame 0, cv2)", lambda: super_resolve(frames, 4, method="bicubic"), max(repeat, 5)),
             ("registration only", lambda: register(frames), repeat),
             ("classical (registration + MAP at x4, 20 L-BFGS iterations)",
              lambda: super_resolve(frames, 4, method="classical"), repeat),
             ("classical, the same solve with torch's L-BFGS (the code before issue 16's own L-BFGS)", previous_lbfgs,
              repeat),
             ("classical, the same solve in torch's operations (CUDA path; the CPU code before issue 16)",
              torch_operations, repeat),
             ("classical, MAP solved at x2 + bicubic (`solve_scale=2`, incl. registration)",
              lambda: map_super_resolve(frames, register(frames), 4, solve_scale=2), repeat)]
    if have_net:
        network_super_resolve(frames, 4)  # load the weights, warm up
        cases += [("network: registration + MAP at x2 + CNN + bicubic", lambda: network_super_resolve(frames, 4),
                   repeat)]
    rows, base = [], None
    for label, fn, n in cases:
        wall, cpu = timed(fn, n)
        base = base or wall
        rows.append(f"| {label} | {wall:.3g} | {cpu:.3g} | {wall / base:.0f} | {'yes' if wall <= 2.0 else 'no'} |")
    return rows


def lightfield_rows(have_net: bool, seeds=(5, 6)) -> list[str]:
    """Light-field depth of a 60 um step from one low-resolution EI frame vs from its super-resolved burst.

    The simulator renders the autostereoscopic head (MLA at a = 5 f, as tests/test_lightfield_depth.py) at 3.45 um
    pixels with the object displaced by the vibration (the lenslets stay on the sensor); the low-resolution camera
    integrates 2x2 of those pixels (6.9 um), 12-bit sensor noise.
    """
    optics = MlaOptics(image_distance_um=5 * 5600.0)
    sensor = SensorModel(bit_depth=12)

    def geometry(pixel_um):
        return MlaGeometry(pitch_um=optics.pitch_um, focal_length_um=optics.focal_length_um, gap_um=optics.gap_um,
                           pixel_um=pixel_um, magnification=optics.magnification)

    def area(image):
        return cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)

    results: dict[str, list[float]] = {}
    measured = []
    for seed in seeds:
        surface = surfaces.step((700, 900), optics.px_um, height_um=60.0, texture_scale_um=10.0, texture_seed=seed)
        renderer = optics.renderer(surface)
        rng = np.random.default_rng(seed)
        offsets = vibration_shifts(seed)
        views = [renderer.render_view(0.0, tuple(o)) for o in offsets]
        burst = np.stack([sensor.expose(area(v), rng) for v in views])
        white_lr = sensor.expose(area(renderer.white()), rng)
        white_hr = sensor.expose(renderer.white(), rng).astype(np.float32)
        grid_lr, grid_hr = calibrate_grid(white_lr), calibrate_grid(white_hr)
        measured.append(np.abs(register(burst)[1:]).max())
        frames = {"low-resolution frame 0 (6.9 um px)": (burst[0], white_lr, grid_lr, 6.9),
                  "bicubic x2": (super_resolve(burst, 2, method="bicubic"), white_hr, grid_hr, 3.45),
                  "classical x2 (4 frames)": (super_resolve(burst, 2, method="classical", psf_sigma_px=0.0),
                                              white_hr, grid_hr, 3.45),
                  "classical x2, frame 0 alone (same solver)": (
                      map_super_resolve(burst[:1], np.zeros((1, 2)), 2, psf_sigma_px=0.0), white_hr, grid_hr, 3.45)}
        if have_net:
            frames["network x2 (4 frames)"] = (super_resolve(burst, 2, method="network"), white_hr, grid_hr, 3.45)
        frames["high-resolution frame (3.45 um px, reference)"] = (sensor.expose(views[0], rng), white_hr, grid_hr,
                                                                   3.45)
        for label, (frame, white, grid, pixel_um) in frames.items():
            depth = depth_from_light_field(correct_frame(frame, white=white), grid, geometry(pixel_um),
                                           range_um=(-30.0, 90.0), n_planes=48, device="numpy")
            px, py = depth.x_um / surface.px_um, depth.y_um / surface.px_um
            ix = np.clip(np.rint(px).astype(int), 0, surface.shape[1] - 1)
            iy = np.clip(np.rint(py).astype(int), 0, surface.shape[0] - 1)
            truth = surface.height_um[iy[:, None], ix[None, :]]
            inside = ((px >= 0) & (px <= surface.shape[1] - 1))[None, :] & \
                ((py >= 0) & (py <= surface.shape[0] - 1))[:, None]
            valid = depth.valid & inside
            err = depth.height_um[valid] - truth[valid]
            results.setdefault(label, []).append(float(np.sqrt(np.mean(err**2))))
    rows = [f"| {label} | {statistics.mean(v):.1f} |" for label, v in results.items()]
    rows.append(f"| (largest offset `register` measures on the raw EI bursts) | {max(measured):.3f} px |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--bursts", type=int, default=10, help="simulator bursts per vibration level")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    have_net = WEIGHTS_PATH.is_file()
    sim_sigma = MicroscopeOptics().diffraction_sigma_um / MicroscopeOptics().px_um

    lines = [
        "## Super-resolution (issue 7)",
        "",
        f"Command: `.venv/bin/python bench/bench_superres.py --threads {args.threads} --repeat {args.repeat} "
        f"--bursts {args.bursts}` ({datetime.now(timezone.utc):%Y-%m-%d}, {platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} torch threads, torch {torch.__version__}, CPU).",
        "",
        "### Registration (simulator bursts, default sensor noise)",
        "",
        "`drivers.sim.render_focus_stack` of a flat procedural-textured plane in focus, 192x192, 4 frames, "
        "8-bit default sensor (10 ke- full well, 3 e- read noise), machine vibration of the given radial RMS; "
        "error = estimate - true offset of frames 1..3 against frame 0, RMS per axis, px.",
        "",
        "| vibration RMS (px) | offsets | phase correlation (Hanning) | `register` (+ LK/ESM refinement) |",
        "| --- | --- | --- | --- |",
        *registration_rows(args.bursts),
        "",
    ]
    for psf, label in ((0.3, "aliasing optics (PSF sigma 0.3 px)"),
                       (round(sim_sigma, 2), f"the simulator's default microscope (PSF sigma {sim_sigma:.2f} px)")):
        for scale in (2, 4):
            rows, mean = quality_rows(scale, psf, have_net)
            header = list(mean)
            lines += [
                f"### x{scale}, {label}: PSNR (dB) / SSIM",
                "",
                "| held-out image | " + " | ".join(header) + " |",
                "| --- " * (len(header) + 1) + "|",
                *rows,
                "",
            ]
    speed = speed_rows(have_net, args.repeat)
    load = os.getloadavg()[0]
    lines += [
        "Held-out bursts: scikit-image's `camera`, `moon`, `brick` and the simulator's procedural texture "
        "(seed 1000), none used in training; 512x512 ground truth at the output sampling, 4 frames through "
        "`processing.superres.forward.degrade` (shift, Gaussian PSF, pixel-area integration, decimation) with the "
        "simulator's vibration (1 px RMS, 10 ms frame interval) and its 8-bit default sensor. PSNR and SSIM "
        "(scikit-image defaults: uniform 7x7 window) with data range 1.0 (relative irradiance) on the image less "
        f"a border of {CROP_PX} input pixels; outputs clipped to [0, 1].",
        "",
        "### Downstream: light-field depth RMSE of a 60 um step, mean of 2 scenes",
        "",
        "| input of `processing.lightfield.depth_from_light_field` | height RMSE (um) |",
        "| --- | --- |",
        *lightfield_rows(have_net),
        "",
        "Simulated autostereoscopic head (MLA at a = 5 f), object displaced by the vibration (1 px RMS) with the "
        "lenslets fixed on the sensor; low-resolution camera = 2x2-binned 3.45 um pixels, 12-bit noise; 48 planes "
        "over -30..90 um; RMSE over valid pixels against the ground truth.",
        "",
        "### Speed: 4 frames of 512x512 -> x4 (2048x2048)",
        "",
        "Goal (issue 7): <= 2 s wall for the classical solver and for the network on this CPU. Median of "
        f"{args.repeat} runs, {args.threads} torch/OpenCV threads; CPU s = process "
        "time of all threads.",
        "",
        f"Load average (1 min) when it finished: {load:.1f} on {os.cpu_count()} cores (other jobs share the "
        "machine; wall times scale with it, CPU times much less).",
        "",
        "| method | wall s (median) | CPU s | wall ratio to bicubic | wall <= 2 s (goal) |",
        "| --- | --- | --- | --- | --- |",
        *speed,
        "",
    ]
    publish("\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
