"""Light-field benchmark: grid calibration of a 2456x2058 white image, refocusing + depth of one 2456x2058 frame
into 64 planes, and the depth accuracy on simulated step, spherical cap and pyramids.

Run: ``.venv/bin/python bench/bench_lightfield.py``; writes the "Light field" section of docs/benchmarks.md
(``--no-write`` prints only). Times are medians of ``--repeats`` runs, each with the median ratio to a baseline
timed back to back with it: one ``cv2.GaussianBlur`` (sigma 2 px) of a float32 frame of the sensor's size (the
simulator benchmark's baseline), so the ratios stay comparable on a loaded or another machine. Targets (issue 5):
calibration <= 0.5 s for 2456x2058 (PlenoptiCam, the open-source reference, ~2 s on this machine per the issue).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_sim import blur_baseline
from bench_sim import versus_baseline as _versus_baseline_ms
from benchdoc import publish

from drivers.sim import SensorModel, surfaces
from drivers.sim.mla import MlaOptics
from processing.lightfield import (
    COSTS,
    MlaGeometry,
    calibrate_grid,
    correct_frame,
    depth_from_light_field,
    extract_elemental_images,
    fit_height_scale,
    refocus,
)
from processing.sff import shape_from_focus

FULL = (2058, 2456)


def versus_baseline(fn, baseline, repeats: int) -> tuple[float, float, float]:
    """bench_sim's timing (warm-up, then ``fn`` and ``baseline`` back to back), in seconds."""
    t_ms, b_ms, ratio = _versus_baseline_ms(fn, baseline, repeats)
    return t_ms / 1e3, b_ms / 1e3, ratio


def vignetted_white(optics: MlaOptics, shape, vignetting=0.4, bit_depth=8, seed=0):
    renderer = optics.renderer(surfaces.tilted_plane(shape, optics.px_um, slope_x=0.0, texture="none"))
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    white = SensorModel(bit_depth=bit_depth).expose(renderer.white() * (1 - vignetting * r2),
                                                    np.random.default_rng(seed))
    return white, renderer.grid


def grid_errors(grid, truth, shape, pitch_px):
    h, w = shape
    c = truth.centres_px
    r = pitch_px / 2
    inner = c[(c.min(axis=1) >= r) & (c[:, 0] <= w - 1 - r) & (c[:, 1] <= h - 1 - r)]
    dist, k = cKDTree(grid.centers_px).query(inner)
    found = dist < r
    err = grid.centers_px[k[found]] - inner[found]
    return int(found.sum()), len(inner), float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


def bench_calibration(repeats: int) -> list[str]:
    rows = []
    baseline = blur_baseline(FULL)
    for label, kw in (("rectangular, 43.5 px (seed 001 Table 1)", dict()),
                      ("hexagonal, 43.5 px, 1.5 deg, offset (0.37, -0.21) px",
                       dict(packing="hexagonal", rotation_deg=1.5, offset_px=(0.37, -0.21))),
                      ("rectangular, 17.4 px (60 um pitch), -0.8 deg", dict(pitch_um=60.0, rotation_deg=-0.8))):
        optics = MlaOptics(**kw)
        white, truth = vignetted_white(optics, FULL)
        grid = calibrate_grid(white)
        found, total, rms = grid_errors(grid, truth, FULL, optics.pitch_px)
        t, _, ratio = versus_baseline(lambda white=white: calibrate_grid(white), baseline, repeats)
        rows.append(f"| {label} | {found}/{total} | {rms:.4f} | {grid.pitch_px - optics.pitch_px:+.4f} | "
                    f"{np.degrees(grid.rotation_rad) - optics.rotation_deg:+.4f} | {t:.3f} | {ratio:.0f} |")
    return [
        "Calibration of a 2456x2058 white image (simulator MLA, radial vignetting 40 % at the corners, Mono8 "
        "sensor noise): `calibrate_grid(white)`.",
        "",
        "| lattice | interior lenslets found | centre RMS error (px) | pitch error (px) | rotation error (deg) "
        "| time (s) | time / blur |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        *rows,
    ]


def geometry_of(optics: MlaOptics) -> MlaGeometry:
    return MlaGeometry(pitch_um=optics.pitch_um, focal_length_um=optics.focal_length_um, gap_um=optics.gap_um,
                       pixel_um=optics.sensor_pixel_um, magnification=optics.magnification)


def bench_depth_speed(repeats: int) -> list[str]:
    optics = MlaOptics(image_distance_um=5 * 5600.0)
    white, _ = vignetted_white(optics, FULL, vignetting=0.0, bit_depth=12)
    grid = calibrate_grid(white)
    part = surfaces.truncated_pyramids(FULL, optics.px_um, height_um=100.0, texture_scale_um=10.0)
    raw = SensorModel(bit_depth=12).expose(optics.renderer(part).render(0.0), np.random.default_rng(1))
    frame = correct_frame(raw, white=white)
    geo = geometry_of(optics)
    planes = geo.disparity_px(np.linspace(-50.0, 150.0, 64))
    baseline = blur_baseline(FULL)
    rows = []
    eis = extract_elemental_images(frame, grid)
    t_ext, _, r_ext = versus_baseline(lambda: extract_elemental_images(frame, grid), baseline, repeats)
    rows.append(f"| EI extraction ({len(eis.images)} EIs of {eis.images.shape[1]}^2 px) | numpy | {t_ext:.3f} | "
                f"{r_ext:.0f} |")
    stack = refocus(eis, planes, device="numpy")
    for device in ("numpy", "cpu") + (("cuda",) if _cuda() else ()):
        t, _, r = versus_baseline(lambda device=device: refocus(eis, planes, device=device), baseline,
                                  max(1, repeats // 2))
        rows.append(f"| refocus, 64 planes -> {stack.stack.shape[1]}x{stack.stack.shape[2]} | "
                    f"{'torch ' + device if device != 'numpy' else 'numpy'} | {t:.3f} | {r:.0f} |")
    t, _, r = versus_baseline(lambda: refocus(eis, planes, device="numpy", variance=True), baseline,
                              max(1, repeats // 2))
    rows.append(f"| refocus with the views' variance (`variance=True`) | numpy | {t:.3f} | {r:.0f} |")
    from processing.lightfield.depth import SFF_DEFAULTS

    t_sff, _, r_sff = versus_baseline(lambda: shape_from_focus(stack.stack, planes, **SFF_DEFAULTS), baseline,
                                      max(1, repeats // 2))
    rows.append(f"| shape_from_focus of the stack | numpy/OpenCV | {t_sff:.3f} | {r_sff:.0f} |")
    t_all, _, r_all = versus_baseline(
        lambda: depth_from_light_field(frame, grid, geo, disparities_px=planes, device="numpy"), baseline,
        max(1, repeats // 2))
    rows.append(f"| whole `depth_from_light_field` (after `correct_frame`) | numpy | {t_all:.3f} | {r_all:.0f} |")
    t_var, _, r_var = versus_baseline(
        lambda: depth_from_light_field(frame, grid, geo, disparities_px=planes, device="numpy", cost="variance"),
        baseline, max(1, repeats // 2))
    rows.append(f"| whole `depth_from_light_field(..., cost='variance')` | numpy | {t_var:.3f} | {r_var:.0f} |")
    return [
        "Refocusing + depth of one 2456x2058 frame (pyramids, simulator MLA at a = 5 f) into 64 planes evenly "
        "spaced in disparity over -50..150 um:",
        "",
        "| step | implementation | time (s) | time / blur |",
        "| --- | --- | --- | --- |",
        *rows,
    ]


def _cuda() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def measure_depth(optics, white, grid, geo, part, range_um, seed=1, **options):
    """``depth_from_light_field`` of one simulated frame: errors on the valid points against the simulator's
    heights at each point's lateral position, coverage = valid / all object points of the grid, the step height
    (difference of the medians above and below half the part's height) and the depth itself."""
    shape = part.shape
    raw = SensorModel(bit_depth=12).expose(optics.renderer(part).render(0.0), np.random.default_rng(seed))
    depth = depth_from_light_field(correct_frame(raw, white=white), grid, geo, range_um=range_um, n_planes=64,
                                   device="numpy", **options)
    px, py = depth.x_um / part.px_um, depth.y_um / part.px_um
    inside = ((px >= 0) & (px <= shape[1] - 1))[None, :] & ((py >= 0) & (py <= shape[0] - 1))[:, None]
    ix = np.clip(np.rint(px).astype(int), 0, shape[1] - 1)
    iy = np.clip(np.rint(py).astype(int), 0, shape[0] - 1)
    truth = part.height_um[iy[:, None], ix[None, :]]
    valid = depth.valid & inside
    half = 0.5 * float(part.height_um.max())
    top, bottom = valid & (truth > half), valid & (truth < half)
    step = float(np.median(depth.height_um[top]) - np.median(depth.height_um[bottom]))
    return depth.height_um[valid] - truth[valid], float(valid.sum() / inside.sum()), step, depth


def bench_accuracy() -> list[str]:
    shape = (700, 900)
    optics = MlaOptics(image_distance_um=5 * 5600.0)
    white, _ = vignetted_white(optics, shape, vignetting=0.0, bit_depth=12)
    grid = calibrate_grid(white)
    geo = geometry_of(optics)

    def step_part(height_um, seed):
        return surfaces.step(shape, optics.px_um, height_um=height_um, texture_scale_um=10.0, texture_seed=seed)

    # Scale calibration (fit_height_scale) on a 100 um step, texture 3, range a step beyond either level, with
    # the cost it calibrates.
    calibrated = {}
    for cost in COSTS:
        *_, reference = measure_depth(optics, white, grid, geo, step_part(100.0, 3), (-100.0, 200.0), cost=cost)
        calibrated[cost] = fit_height_scale(reference, geo, step_um=100.0)
    rows = []
    parts = (
        ("step 100 um", step_part(100.0, 3), (-50.0, 150.0)),
        ("step 100 um", step_part(100.0, 3), (-100.0, 200.0)),
        ("step 60 um", step_part(60.0, 5), (-30.0, 90.0)),
        ("spherical cap 100 um", surfaces.spherical_cap(shape, optics.px_um, radius_um=400.0, height_um=100.0,
                                                        texture_scale_um=10.0, texture_seed=4), (-50.0, 150.0)),
        ("truncated pyramids 100 um", surfaces.truncated_pyramids(shape, optics.px_um, height_um=100.0,
                                                                  texture_scale_um=10.0, texture_seed=5),
         (-50.0, 150.0)),
    )
    for cost in COSTS:
        for label, part, rng_um in parts:
            cells = []
            for g in (geo, calibrated[cost]):
                err, coverage, step, _ = measure_depth(optics, white, grid, g, part, rng_um, cost=cost)
                rmse = float(np.sqrt(np.mean(err ** 2)))
                cells.append(f"{rmse:.1f} | {100 * rmse / (rng_um[1] - rng_um[0]):.1f} % | "
                             f"{np.median(np.abs(err)):.1f} | {100 * coverage:.0f} % | "
                             + (f"{step:.1f}" if label.startswith("step") else ""))
            rows.append(f"| {label} | {cost} | {rng_um[0]:.0f}..{rng_um[1]:.0f} | {cells[0]} | {cells[1]} |")
    seeds = (3, 5, 7, 11)
    spread = []
    for cost in COSTS:
        for height, ranges in ((100.0, ((-50.0, 150.0), (-100.0, 200.0))), (60.0, ((-30.0, 90.0), (-50.0, 150.0)))):
            for rng_um in ranges:
                cells = []
                for g in (geo, calibrated[cost]):
                    steps = [measure_depth(optics, white, grid, g, step_part(height, s), rng_um, seed=s, cost=cost)[2]
                             for s in seeds]
                    off = 100 * (np.array(steps) / height - 1)
                    cells.append(" ".join(f"{v:.1f}" for v in steps) + f" | {off.min():+.1f}..{off.max():+.1f} % | "
                                 f"{int(np.sum(np.abs(off) <= 2.0))}/{len(steps)}")
                spread.append(f"| {height:.0f} um | {cost} | {rng_um[0]:.0f}..{rng_um[1]:.0f} | {cells[0]} | "
                              f"{cells[1]} |")
    tilts = []
    for slope in (0.05, 0.10, 0.15):
        plane = surfaces.tilted_plane(shape, optics.px_um, slope_x=slope, offset_um=-30.0, texture_scale_um=10.0,
                                      texture_seed=6)
        cells = []
        for cost in COSTS:
            err, _, _, depth = measure_depth(optics, white, grid, geo, plane, (-50.0, 100.0), seed=6, cost=cost)
            fitted = fit_height_scale(depth, geo, slope=(slope, 0.0)).height_scale
            cells.append(f"{fitted:.3f} | {np.sqrt(np.mean(err ** 2)):.1f}")
        tilts.append(f"| {slope:.2f} | {slope * shape[1] * optics.px_um:.0f} | {cells[0]} | {cells[1]} |")
    return [
        "Depth accuracy on a 700x900 sensor (simulator MLA at a = 5 f, 12-bit noise, texture 10 um, 64 planes, "
        "default options): RMSE and median |error| on valid points against the simulator's heights at each point's "
        "lateral position; coverage = valid / all object points of the grid (its outer ~20 px are seen by part of "
        "their lenses only and are invalid). Design scale: `height_scale = 1` (the simulator's optics are the design "
        "data); calibrated: `fit_height_scale` on the 100 um step measured over -100..200 um with the same cost "
        f"(`height_scale` {calibrated['focus'].height_scale:.4f} focus, {calibrated['variance'].height_scale:.4f} "
        "variance), the planes placed with it. Cost: `focus` (the default, the seeds' Tenengrad of the refocused "
        "images) or `variance` (`cost='variance'`, the views' variance).",
        "",
        "| surface | cost | range (um) | RMSE (um) | RMSE / range | median abs error (um) | coverage "
        "| step measured (um) | calibrated: RMSE (um) | RMSE / range | median abs error (um) | coverage "
        "| step measured (um) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        f"Step height over texture (and noise) seeds {', '.join(map(str, seeds))} (issue goal: within 2 %):",
        "",
        "| step | cost | range (um) | design scale: measured (um) | error | within 2 % | calibrated: measured (um) "
        "| error | within 2 % |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *spread,
        "",
        "Tilted planes (texture seed 6, offset -30 um, range -50..100 um, design scale): the `height_scale` that "
        "`fit_height_scale(depth, geometry, slope=(s, 0))` fits (1 = the design data, which are exact here) and the "
        "RMSE:",
        "",
        "| slope | height over the field (um) | focus: fitted scale | RMSE (um) | variance: fitted scale | RMSE (um) |",
        "| --- | --- | --- | --- | --- | --- |",
        *tilts,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2, help="OpenCV and torch threads")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    body = bench_calibration(args.repeats) + [""] + bench_depth_speed(args.repeats) + [""] + bench_accuracy()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    lines = [
        "## Light field",
        "",
        f"Command: `.venv/bin/python bench/bench_lightfield.py --repeats {args.repeats} --threads {args.threads}` "
        f"({datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {load:.1f} at the end, OpenCV/torch threads {args.threads}). Median "
        "times; time / blur = median ratio to one `cv2.GaussianBlur` (sigma 2 px) of a 2456x2058 float32 frame "
        "timed back to back with it.",
        "",
        *body,
        "",
    ]
    publish("\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
