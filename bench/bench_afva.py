"""Adaptive focus volume aggregation (seed 001, issue 6) against box aggregation: accuracy, repeatability, cost.

Run from the repository root; each part stores its table in bench/afva_results/<part>.json (so the parts can run
as separate processes) and ``--write`` puts the tables it finds into the AFVA section of docs/benchmarks.md::

    .venv/bin/python bench/bench_afva.py accuracy            # simulated scenes, box vs AFVA, same refinement
    .venv/bin/python bench/bench_afva.py lightfield          # one refocused light-field stack
    .venv/bin/python bench/bench_afva.py repeat --runs 10    # seed 001 Fig. 8: fresh noise, retrained each time
    .venv/bin/python bench/bench_afva.py cost                # training + inference time at full size
    .venv/bin/python bench/bench_afva.py --write             # docs/benchmarks.md from the stored parts

Metrics on valid points, depths in Z steps (planes for the light field): RMSE against the simulator's truth,
coverage (share of valid points), and bumpiness (Honauer et al., "A dataset and evaluation methodology for depth
estimation on 4D light fields", ACCV 2016): the Frobenius norm of the Hessian of the error, clipped at 0.05 and
times 100, averaged over valid points away from creases of the true surface.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchdoc import write_section

from drivers.sim import render_focus_stack, surfaces
from processing.afva import HALO_PX, aggregate_focus_volume
from processing.sff import shape_from_focus

RESULTS = ROOT / "bench" / "afva_results"
PX_UM = 0.69
DZ_UM = 3.0


SCENES = ("truncated_pyramids", "step", "v_grooves", "spherical_cap")


def scene(name: str, shape: tuple[int, int]):
    """The accuracy scenes of docs/processing.md at half the relief and pitch, to fit small volumes."""
    if name == "truncated_pyramids":
        return surfaces.truncated_pyramids(shape, PX_UM, height_um=15.0, pitch_um=30.0)
    if name == "step":
        return surfaces.step(shape, PX_UM, height_um=15.0)
    if name == "v_grooves":
        return surfaces.v_grooves(shape, PX_UM, depth_um=15.0, pitch_um=30.0, land_frac=0.5)
    if name == "spherical_cap":
        return surfaces.spherical_cap(shape, PX_UM, radius_um=25.0, height_um=15.0)
    raise KeyError(name)


def sweep(name: str, shape: tuple[int, int], seed: int = 0):
    surf = scene(name, shape)
    z = np.arange(surf.height_um.min() - 8.0, surf.height_um.max() + 8.0 + 1e-9, DZ_UM)
    return render_focus_stack(surf, z, seed=seed)


def bumpiness(err_steps: np.ndarray, truth_steps: np.ndarray, valid: np.ndarray) -> float:
    """HCI bumpiness (x100) of the error over valid points whose 5x5 neighbourhood is valid and away (3 px) from
    creases and jumps of the truth (where its own Hessian exceeds the clip)."""
    def hessian_norm(a: np.ndarray) -> np.ndarray:
        gy, gx = np.gradient(a)
        gyy, gyx = np.gradient(gy)
        gxy, gxx = np.gradient(gx)
        return np.sqrt(gxx**2 + gyy**2 + gxy**2 + gyx**2)

    crease = cv2.dilate((hessian_norm(truth_steps) > 0.05).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    inner = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    mask = inner & ~crease
    if not mask.any():
        return float("nan")
    return float(100.0 * np.minimum(hessian_norm(np.where(valid, err_steps, 0.0)), 0.05)[mask].mean())


def scores(depth: np.ndarray, truth: np.ndarray, step: float) -> dict[str, float]:
    valid = np.isfinite(depth)
    err = (depth - truth) / step
    return dict(rmse=float(np.sqrt(np.mean(err[valid] ** 2))), coverage=float(valid.mean()),
                bumpiness=bumpiness(err, truth / step, valid))


def common_rmse(depth: np.ndarray, truth: np.ndarray, mask: np.ndarray, step: float) -> float:
    """RMSE over ``mask`` (the points both aggregations measured), in steps."""
    return float(np.sqrt(np.mean(((depth - truth)[mask] / step) ** 2)))


def part_accuracy(args) -> dict:
    # Scenes run separately (--scenes) replace their rows in the stored table.
    stored = RESULTS / "accuracy.json"
    rows = [r for r in json.loads(stored.read_text())["rows"] if r["scene"] not in args.scenes] \
        if stored.exists() else []
    for name in args.scenes:
        fs = sweep(name, (args.size, args.size))
        box = shape_from_focus(fs.stack, fs.z_um)
        afva = shape_from_focus(fs.stack, fs.z_um, aggregation="afva", afva_epochs=args.epochs, afva_device="cpu")
        both = box.valid & afva.valid
        rows.append(dict(scene=name, shape=list(fs.stack.shape), box=scores(box.depth_um, fs.height_um, DZ_UM),
                         afva=scores(afva.depth_um, fs.height_um, DZ_UM), both=float(both.mean()),
                         box_both=common_rmse(box.depth_um, fs.height_um, both, DZ_UM),
                         afva_both=common_rmse(afva.depth_um, fs.height_um, both, DZ_UM),
                         box_raw=scores(box.depth_raw_um, fs.height_um, DZ_UM),
                         afva_raw=scores(afva.depth_raw_um, fs.height_um, DZ_UM), train_s=afva.aggregation["train_s"]))
        print(rows[-1], flush=True)
    return dict(epochs=args.epochs, rows=rows)


def part_lightfield(args) -> dict:
    from drivers.sim import SensorModel
    from drivers.sim.mla import MlaOptics
    from processing.lightfield import (
        MlaGeometry,
        calibrate_grid,
        correct_frame,
        depth_from_light_field,
    )

    # The configuration of tests/test_lightfield_depth.py (lenslets' sharp plane at 5 f: ~10 EIs per point).
    optics = MlaOptics(image_distance_um=5 * 5600.0)
    shape = (args.lf_shape, args.lf_shape)
    geometry = MlaGeometry(pitch_um=optics.pitch_um, focal_length_um=optics.focal_length_um, gap_um=optics.gap_um,
                           pixel_um=optics.sensor_pixel_um, magnification=optics.magnification)
    sensor = SensorModel(bit_depth=12)
    white = sensor.expose(optics.renderer(surfaces.tilted_plane(shape, optics.px_um, slope_x=0.0, texture="none"))
                          .white(), np.random.default_rng(0))
    grid = calibrate_grid(white)
    surf = surfaces.truncated_pyramids(shape, optics.px_um, height_um=40.0, pitch_um=100.0, texture_scale_um=10.0)
    raw = sensor.expose(optics.renderer(surf).render(0.0), np.random.default_rng(1))
    frame = correct_frame(raw, white=white)
    common = dict(range_um=(-10.0, 50.0), n_planes=args.lf_planes, device="cpu")
    box = depth_from_light_field(frame, grid, geometry, **common)
    afva = depth_from_light_field(frame, grid, geometry, aggregation="afva", afva_epochs=args.epochs,
                                  afva_device="cpu", **common)
    px = box.x_um / surf.px_um
    py = box.y_um / surf.px_um
    h, w = surf.shape
    ix = np.clip(np.rint(px).astype(int), 0, w - 1)
    iy = np.clip(np.rint(py).astype(int), 0, h - 1)
    inside = ((px >= 0) & (px <= w - 1))[None, :] & ((py >= 0) & (py <= h - 1))[:, None]
    truth = surf.height_um[iy[:, None], ix[None, :]]
    plane_um = float(np.abs(np.diff(geometry.height_um(box.planes_px))).mean())

    def on_surface(d):
        return np.where(inside, d, np.nan)
    out = dict(epochs=args.epochs, stack=[len(box.planes_px), *box.height_um.shape], plane_um=plane_um,
               box=scores(on_surface(box.height_um), truth, plane_um),
               afva=scores(on_surface(afva.height_um), truth, plane_um), train_s=afva.focus.aggregation["train_s"])
    print(out, flush=True)
    return out


def part_repeat(args) -> dict:
    depths: dict[str, list[np.ndarray]] = {"box": [], "afva": []}
    for run in range(args.runs):
        fs = sweep(args.scene, (args.size, args.size), seed=100 + run)
        depths["box"].append(shape_from_focus(fs.stack, fs.z_um).depth_um)
        # A fresh model every run, with its own initial weights (seed 001: "retrained ... without pre-trained
        # weights").
        depths["afva"].append(shape_from_focus(fs.stack, fs.z_um, aggregation="afva", afva_epochs=args.epochs,
                                               afva_seed=run, afva_device="cpu").depth_um)
        print("run", run, flush=True)
    out = dict(runs=args.runs, epochs=args.epochs, scene=args.scene,
               shape=[int(fs.stack.shape[0]), args.size, args.size])
    for key, maps in depths.items():
        d = np.stack(maps)
        always = np.isfinite(d).all(axis=0)
        out[key] = dict(std_um=float(np.std(d[:, always], axis=0, ddof=1).mean()), always=float(always.mean()))
    print(out, flush=True)
    return out


def part_cost(args) -> dict:
    rows = []
    for k, h, w in ((32, 256, 256), (35, 576, 768)):
        surf = surfaces.truncated_pyramids((h, w), PX_UM, height_um=float(3 * (k - 6)), pitch_um=80.0)
        z = surf.height_um.min() - 8.0 + DZ_UM * np.arange(k)
        stack = render_focus_stack(surf, z, seed=0).stack
        started = time.perf_counter()
        box = shape_from_focus(stack, z)
        box_s = time.perf_counter() - started
        tiles = -(-h // args.tile_px) * -(-w // args.tile_px)
        if tiles == 1:
            run = aggregate_focus_volume(stack, box.index, epochs=args.timed_epochs, device="cpu",
                                         tile_px=args.tile_px)
            infer_s, timed = run.infer_s, "all"
        else:
            # Every tile is at most tile + 2 halo square: time one such region, count it for every tile.
            side = args.tile_px + 2 * HALO_PX
            run = aggregate_focus_volume(stack[:, :side, :side], box.index[:side, :side], epochs=args.timed_epochs,
                                         device="cpu", tile_px=side)
            infer_s, timed = run.infer_s * tiles, f"1 of {tiles}, x {tiles}"
        rows.append(dict(shape=[k, h, w], box_s=box_s, epoch_s=run.train_s / args.timed_epochs,
                         timed_epochs=args.timed_epochs, infer_s=infer_s, tiles=tiles, timed_tiles=timed,
                         crop=list(run.crop_px)))
        print(rows[-1], flush=True)
    return dict(rows=rows, threads=torch.get_num_threads(), load=os.getloadavg()[0], machine=platform.machine())


def _section() -> str:
    parts = {p.stem: json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))}
    lines = ["## AFVA (issue 6)", ""]
    measured = ", ".join(f"{name} {part.get('measured_utc', 'undated')}" for name, part in parts.items())
    lines.append("Command: `.venv/bin/python bench/bench_afva.py {accuracy,lightfield,repeat,cost}` then `--write` "
                 f"(parts measured, UTC: {measured}; {platform.machine()}, "
                 "this shared 2-core CPU; no GPU was available to these sessions). Box = the default pipeline "
                 "(Tenengrad, 5x5 box); AFVA = `aggregation=\"afva\"`; both with the same interpolation, confidence "
                 "and refinement. See docs/afva.md.")
    if "accuracy" in parts:
        acc = parts["accuracy"]
        lines += ["", f"Accuracy, simulated Z-sweeps ({acc['epochs']} epochs; RMSE in Z steps of 3 µm, bumpiness "
                  "x100, refined results; raw = before refinement):", "",
                  "| scene | K x H x W | box RMSE | AFVA RMSE | box cov. | AFVA cov. | RMSE box / AFVA on common "
                  "points (share) | box bump. | AFVA bump. | box raw RMSE | AFVA raw RMSE | training (s) |",
                  "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in acc["rows"]:
            b, a, br, ar = r["box"], r["afva"], r["box_raw"], r["afva_raw"]
            lines.append(f"| {r['scene']} | {'x'.join(map(str, r['shape']))} | {b['rmse']:.3f} | {a['rmse']:.3f} | "
                         f"{b['coverage']:.3f} | {a['coverage']:.3f} | {r['box_both']:.3f} / {r['afva_both']:.3f} "
                         f"({r['both']:.2f}) | {b['bumpiness']:.2f} | {a['bumpiness']:.2f} | "
                         f"{br['rmse']:.3f} | {ar['rmse']:.3f} | {r['train_s']:.0f} |")
    if "lightfield" in parts:
        lf = parts["lightfield"]
        b, a = lf["box"], lf["afva"]
        lines += ["", f"Refocused light-field stack ({'x'.join(map(str, lf['stack']))} planes x px, truncated "
                  f"pyramids 40 µm high, 100 µm pitch, {lf['epochs']} epochs; errors in planes of {lf['plane_um']:.2f} µm):", "",
                  "| aggregation | RMSE (planes) | coverage | bumpiness |", "| --- | ---: | ---: | ---: |",
                  f"| box | {b['rmse']:.3f} | {b['coverage']:.3f} | {b['bumpiness']:.2f} |",
                  f"| AFVA | {a['rmse']:.3f} | {a['coverage']:.3f} | {a['bumpiness']:.2f} |",
                  "", "nan: no valid point, or none with the neighbours bumpiness needs."]
    if "repeat" in parts:
        rp = parts["repeat"]
        lines += ["", f"Repeatability (seed 001 Fig. 8): {rp['scene']} {'x'.join(map(str, rp['shape']))}, "
                  f"{rp['runs']} runs with fresh noise, AFVA retrained from scratch each run ({rp['epochs']} "
                  "epochs, new initial weights): mean per-pixel standard deviation over the points valid in all "
                  "runs.", "", "| aggregation | mean std (µm) | valid in all runs |", "| --- | ---: | ---: |"]
        for key in ("box", "afva"):
            lines.append(f"| {key} | {rp[key]['std_um']:.4f} | {rp[key]['always']:.3f} |")
    if "cost" in parts:
        c = parts["cost"]
        lines += ["", f"Cost on the CPU ({c['threads']} torch threads, load average {c['load']:.1f} while "
                  "measuring): an epoch is one Adam step on a random crop (all slices); 100-epoch training "
                  "extrapolated from the timed epochs; inference over all tiles, or one tile-with-halo region "
                  "timed and counted for every tile (an upper bound: border tiles are smaller). Ratio = AFVA (100 epochs + "
                  "inference) / box pipeline on the same stack in the same run.", "",
                  "| volume | box pipeline (s) | crop | s / epoch (epochs timed) | 100 epochs (s, extrap.) | tiles "
                  "(timed) | inference (s) | ratio |", "| --- | ---: | --- | ---: | ---: | --- | ---: | ---: |"]
        for r in c["rows"]:
            total = 100 * r["epoch_s"] + r["infer_s"]
            lines.append(f"| {'x'.join(map(str, r['shape']))} | {r['box_s']:.2f} | {'x'.join(map(str, r['crop']))} "
                         f"| {r['epoch_s']:.1f} ({r['timed_epochs']}) | {100 * r['epoch_s']:.0f} | {r['tiles']} "
                         f"({r['timed_tiles']}) | "
                         f"{r['infer_s']:.1f} | {total / r['box_s']:.0f} |")
        lines.append("")
        lines.append("Seed 001 reports 0.827 s per inference on an RTX 2080; no GPU figure could be measured here.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("part", nargs="?", choices=["accuracy", "lightfield", "repeat", "cost"])
    parser.add_argument("--write", action="store_true", help="write docs/benchmarks.md from the stored parts")
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--size", type=int, default=40, help="lateral size of the simulated scenes, px")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES, help="accuracy scenes")
    parser.add_argument("--scene", default="truncated_pyramids", choices=SCENES, help="repeatability scene")
    parser.add_argument("--lf-shape", type=int, default=300, help="light-field frame side, px")
    parser.add_argument("--lf-planes", type=int, default=16)
    parser.add_argument("--timed-epochs", type=int, default=2)
    parser.add_argument("--tile-px", type=int, default=256)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.part:
        out = globals()[f"part_{args.part}"](args)
        out["measured_utc"] = f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M}"
        RESULTS.mkdir(exist_ok=True)
        tmp = RESULTS / f"{args.part}.json.tmp"
        tmp.write_text(json.dumps(out, indent=1))
        os.replace(tmp, RESULTS / f"{args.part}.json")
    if args.write:
        write_section(ROOT / "docs" / "benchmarks.md", _section())
    if not args.part and not args.write:
        parser.error("give a part and/or --write")


if __name__ == "__main__":
    main()
