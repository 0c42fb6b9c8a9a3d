"""Adaptive focus volume aggregation (seed 001; issues 6, 16) against box aggregation: accuracy, repeatability, cost.

AFVA is the prior of processing/afva_prior.pt (bench/train_afva.py), run as it is (``--epochs 0``, the default)
or adapted to each stack for ``--epochs`` steps of the seed's unsupervised loss.

Run from the repository root; each part stores its table in bench/afva_results/<part>.json (so the parts can run
as separate processes) and ``--write`` puts the tables it finds into the AFVA section of docs/benchmarks.md::

    .venv/bin/python bench/bench_afva.py accuracy --threads 1          # simulated scenes, box vs AFVA (prior and
                                                                       # adapted), same refinement
    .venv/bin/python bench/bench_afva.py realtex --threads 1           # bench/realtex_data.py's photo scenes
    .venv/bin/python bench/bench_afva.py lightfield --threads 1        # one refocused light-field stack
    .venv/bin/python bench/bench_afva.py repeat --runs 10 --threads 1  # seed 001 Fig. 8: fresh noise every run
    .venv/bin/python bench/bench_afva.py cost --threads 1              # features + inference (+ adaptation)
    .venv/bin/python bench/bench_afva.py --write                       # docs/benchmarks.md from the stored parts

Metrics on valid points, depths in Z steps (planes for the light field): RMSE against the truth, coverage (share
of valid points), and bumpiness (Honauer et al., "A dataset and evaluation methodology for depth estimation on 4D
light fields", ACCV 2016): the Frobenius norm of the Hessian of the error, clipped at 0.05 and times 100, averaged
over valid points away from creases of the true surface.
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

from benchdoc import BENCHMARKS_MD, write_section

from drivers.sim import render_focus_stack, surfaces
from processing.afva import aggregate_focus_volume
from processing.sff import shape_from_focus

RESULTS = ROOT / "bench" / "afva_results"
PX_UM = 0.69
DZ_UM = 3.0


SCENES = ("truncated_pyramids", "step", "v_grooves", "spherical_cap", "weak_v_grooves")
# The sloped and weak-texture scenes, where issue 16 asks AFVA for 15 % less RMSE than box aggregation.
SLOPED_OR_WEAK = ("truncated_pyramids", "v_grooves", "spherical_cap", "weak_v_grooves")


def scene(name: str, shape: tuple[int, int]):
    """The accuracy scenes of docs/processing.md at half the relief and pitch (the simulator's procedural texture,
    which the prior was not trained on), and the V-grooves at a tenth of the texture contrast."""
    if name == "truncated_pyramids":
        return surfaces.truncated_pyramids(shape, PX_UM, height_um=15.0, pitch_um=30.0)
    if name == "step":
        return surfaces.step(shape, PX_UM, height_um=15.0)
    if name == "v_grooves":
        return surfaces.v_grooves(shape, PX_UM, depth_um=15.0, pitch_um=30.0, land_frac=0.5)
    if name == "spherical_cap":
        return surfaces.spherical_cap(shape, PX_UM, radius_um=25.0, height_um=15.0)
    if name == "weak_v_grooves":
        return surfaces.v_grooves(shape, PX_UM, depth_um=15.0, pitch_um=30.0, land_frac=0.5, contrast=0.08)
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


def compare(stack: np.ndarray, z_um: np.ndarray, truth_um: np.ndarray, epochs: int) -> dict:
    """Box, the AFVA prior and (``epochs`` > 0) the adapted AFVA on one stack: refined and raw scores, the scores
    on the points that box and the prior both keep, and the AFVA times."""
    runs = {"box": shape_from_focus(stack, z_um),
            "afva": shape_from_focus(stack, z_um, aggregation="afva", afva_device="cpu")}
    if epochs:
        runs["adapted"] = shape_from_focus(stack, z_um, aggregation="afva", afva_epochs=epochs, afva_device="cpu")
    both = runs["box"].valid & runs["afva"].valid
    row = dict(shape=list(stack.shape), both=float(both.mean()),
               infer_s=runs["afva"].aggregation["infer_s"])
    for key, r in runs.items():
        row[key] = scores(r.depth_um, truth_um, DZ_UM)
        row[f"{key}_raw"] = scores(r.depth_raw_um, truth_um, DZ_UM)
        row[f"{key}_both"] = common_rmse(r.depth_um, truth_um, both, DZ_UM) if key != "adapted" else None
    if epochs:
        row["train_s"] = runs["adapted"].aggregation["train_s"]
    return row


def part_accuracy(args) -> dict:
    # Scenes run separately (--scenes) replace their rows in the stored table.
    stored = RESULTS / "accuracy.json"
    rows = [r for r in json.loads(stored.read_text())["rows"] if r["scene"] not in args.scenes] \
        if stored.exists() else []
    for name in args.scenes:
        fs = sweep(name, (args.size, args.size))
        rows.append(dict(scene=name, **compare(fs.stack, fs.z_um, fs.height_um, args.epochs)))
        print(rows[-1], flush=True)
    return dict(epochs=args.epochs, size=args.size, rows=rows)


def part_realtex(args) -> dict:
    """bench/realtex_data.py's scenes (an independent renderer over scikit-image's photographs); the held-out
    textures are the benchmark, those marked train were used to tune the box pipeline (none trained the prior)."""
    from bench import realtex_data

    rows = []
    for name, texture, held_out in realtex_data.cases(args.quick):
        sw = realtex_data.sweep(name, texture)
        rows.append(dict(scene=name, texture=texture, held_out=held_out,
                         **compare(sw.stack, sw.z_um, sw.height_um, args.epochs)))
        print({k: rows[-1][k] for k in ("scene", "texture", "box", "afva")}, flush=True)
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
    """Seed 001 Fig. 8: ``runs`` measurements with fresh sensor noise. The prior runs as it is (its result depends
    on the stack alone); with ``--epochs`` the adapted AFVA is also run, with a new adaptation seed every run."""
    keys = ["box", "afva"] + (["adapted"] if args.epochs else [])
    depths: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    for run in range(args.runs):
        fs = sweep(args.scene, (args.size, args.size), seed=100 + run)
        depths["box"].append(shape_from_focus(fs.stack, fs.z_um).depth_um)
        depths["afva"].append(shape_from_focus(fs.stack, fs.z_um, aggregation="afva", afva_device="cpu").depth_um)
        if args.epochs:
            depths["adapted"].append(shape_from_focus(fs.stack, fs.z_um, aggregation="afva", afva_epochs=args.epochs,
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
    """Wall time of the AFVA aggregation (features, ``--epochs`` adaptation steps, tiled inference) against the
    whole box pipeline on the same stack, in the same process."""
    rows = []
    for k, h, w in ((32, 256, 256), (35, 576, 768)):
        surf = surfaces.truncated_pyramids((h, w), PX_UM, height_um=float(3 * (k - 6)), pitch_um=80.0)
        z = surf.height_um.min() - 8.0 + DZ_UM * np.arange(k)
        stack = render_focus_stack(surf, z, seed=0).stack
        started = time.perf_counter()
        box = shape_from_focus(stack, z)
        box_s = time.perf_counter() - started
        started = time.perf_counter()
        run = aggregate_focus_volume(stack, box.index, epochs=args.epochs, device="cpu", tile_px=args.tile_px)
        afva_s = time.perf_counter() - started
        rows.append(dict(shape=[k, h, w], box_s=box_s, afva_s=afva_s, train_s=run.train_s, infer_s=run.infer_s,
                         epochs=args.epochs, tiles=run.tiles, crop=list(run.crop_px)))
        print(rows[-1], flush=True)
    return dict(rows=rows, threads=torch.get_num_threads(), load=os.getloadavg()[0], machine=platform.machine())


def _accuracy_table(rows: list[dict], label) -> list[str]:
    """Refined RMSE (and AFVA / box), coverage, RMSE on the common points, bumpiness and raw RMSE per row."""
    adapted = any("adapted" in r for r in rows)
    head = ["box RMSE", "AFVA RMSE", "AFVA / box"] + (["adapted RMSE"] if adapted else []) + \
        ["box cov.", "AFVA cov.", "common points: box / AFVA (share)", "box bump.", "AFVA bump.", "box raw",
         "AFVA raw", "AFVA (s)"]
    lines = ["| scene | K x H x W | " + " | ".join(head) + " |", "| --- | --- |" + " ---: |" * len(head)]
    for r in rows:
        b, a = r["box"], r["afva"]
        cells = [f"{b['rmse']:.3f}", f"{a['rmse']:.3f}", f"{a['rmse'] / b['rmse']:.2f}"]
        if adapted:
            cells.append(f"{r['adapted']['rmse']:.3f}" if "adapted" in r else "-")
        cells += [f"{b['coverage']:.3f}", f"{a['coverage']:.3f}",
                  f"{r['box_both']:.3f} / {r['afva_both']:.3f} ({r['both']:.2f})", f"{b['bumpiness']:.2f}",
                  f"{a['bumpiness']:.2f}", f"{r['box_raw']['rmse']:.3f}", f"{r['afva_raw']['rmse']:.3f}",
                  f"{r['infer_s']:.1f}"]
        lines.append(f"| {label(r)} | {'x'.join(map(str, r['shape']))} | " + " | ".join(cells) + " |")
    return lines


def _section() -> str:
    parts = {p.stem: json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))}
    lines = ["## AFVA (issue 6)", ""]
    measured = "; ".join(f"`{part.get('command', name)}` {part.get('measured_utc', 'undated')}"
                         for name, part in parts.items())
    lines.append(f"Commands (UTC): {measured}; then `.venv/bin/python bench/bench_afva.py --write` "
                 f"({platform.machine()}, "
                 "this shared 2-core CPU; no GPU was available to these sessions). Box = the default pipeline "
                 "(Tenengrad, 5x5 box); AFVA = `aggregation=\"afva\"`, the prior of processing/afva_prior.pt "
                 "(issue 16, bench/train_afva.py) run as trained; adapted = the prior after `--epochs` steps of "
                 "seed 001's loss on the stack; all with the same interpolation, confidence and refinement. RMSE "
                 "in Z steps (3 µm) on the valid points after refinement, raw = before refinement, bumpiness x100. "
                 "See docs/afva.md.")
    if "accuracy" in parts:
        acc = parts["accuracy"]
        lines += ["", f"Simulated Z-sweeps (drivers/sim, its procedural texture; {acc['epochs']} adaptation "
                  "epochs):", ""] + _accuracy_table(acc["rows"], lambda r: r["scene"])
    if "realtex" in parts:
        rt = parts["realtex"]
        lines += ["", "Real-photo scenes of bench/realtex_data.py (independent renderer; (train) = texture used to "
                  "tune the box pipeline; none of these photos trained the prior; AFVA (s) = features + inference, "
                  "one thread, while another benchmark shared the two cores):", ""] + \
            _accuracy_table(rt["rows"], lambda r: f"{r['scene']} / {r['texture']}" +
                            ("" if r["held_out"] else " (train)"))
        held = [r for r in rt["rows"] if r["held_out"]]
        ratio = np.array([r["afva"]["rmse"] / r["box"]["rmse"] for r in held])
        lines += ["", f"Held-out cases: AFVA / box RMSE median {np.median(ratio):.2f}, range {ratio.min():.2f}-"
                  f"{ratio.max():.2f}; AFVA lower on {int((ratio < 1).sum())} of {len(held)}, at least 15 % "
                  f"lower on {int((ratio <= 0.85).sum())}."]
    if "lightfield" in parts:
        lf = parts["lightfield"]
        b, a = lf["box"], lf["afva"]
        lines += ["", f"Refocused light-field stack ({'x'.join(map(str, lf['stack']))} planes x px, truncated "
                  f"pyramids 40 µm high, 100 µm pitch, {lf['epochs']} epochs; errors in planes of "
                  f"{lf['plane_um']:.2f} µm):", "",
                  "| aggregation | RMSE (planes) | coverage | bumpiness |", "| --- | ---: | ---: | ---: |",
                  f"| box | {b['rmse']:.3f} | {b['coverage']:.3f} | {b['bumpiness']:.2f} |",
                  f"| AFVA | {a['rmse']:.3f} | {a['coverage']:.3f} | {a['bumpiness']:.2f} |",
                  "", "nan: no valid point, or none with the neighbours bumpiness needs."]
    if "repeat" in parts:
        rp = parts["repeat"]
        lines += ["", f"Repeatability (seed 001 Fig. 8): {rp['scene']} {'x'.join(map(str, rp['shape']))}, "
                  f"{rp['runs']} runs with fresh sensor noise; the prior as trained, and adapted for "
                  f"{rp['epochs']} epochs with a new adaptation seed each run: mean per-pixel standard deviation "
                  "over the points valid in all runs.", "", "| aggregation | mean std (µm) | valid in all runs |",
                  "| --- | ---: | ---: |"]
        for key in ("box", "afva", "adapted"):
            if key in rp:
                lines.append(f"| {key} | {rp[key]['std_um']:.4f} | {rp[key]['always']:.3f} |")
    if "cost" in parts:
        c = parts["cost"]
        lines += ["", f"Cost on the CPU ({c['threads']} torch thread(s), load average {c['load']:.1f} while "
                  f"measuring): AFVA = features, {c['rows'][0]['epochs']} adaptation epochs and tiled inference "
                  "(256 px tiles) of the aggregation alone; box = the whole box pipeline on the same stack in the "
                  "same run.", "",
                  "| volume | box pipeline (s) | AFVA (s) | of which adaptation (s) | tiles | ratio |",
                  "| --- | ---: | ---: | ---: | ---: | ---: |"]
        for r in c["rows"]:
            lines.append(f"| {'x'.join(map(str, r['shape']))} | {r['box_s']:.2f} | {r['afva_s']:.1f} | "
                         f"{r['train_s']:.1f} | {r['tiles']} | {r['afva_s'] / r['box_s']:.1f} |")
        lines.append("")
        lines.append("Seed 001 reports 0.827 s per inference on an RTX 2080; no GPU figure could be measured here.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("part", nargs="?", choices=["accuracy", "realtex", "lightfield", "repeat", "cost"])
    parser.add_argument("--write", action="store_true", help="write docs/benchmarks.md from the stored parts")
    parser.add_argument("--epochs", type=int, default=0, help="adaptation epochs (0: the prior alone)")
    parser.add_argument("--quick", action="store_true", help="realtex: one held-out texture per scene")
    parser.add_argument("--size", type=int, default=40, help="lateral size of the simulated scenes, px")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES, help="accuracy scenes")
    parser.add_argument("--scene", default="truncated_pyramids", choices=SCENES, help="repeatability scene")
    parser.add_argument("--lf-shape", type=int, default=300, help="light-field frame side, px")
    parser.add_argument("--lf-planes", type=int, default=16)
    parser.add_argument("--tile-px", type=int, default=256)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.part:
        out = globals()[f"part_{args.part}"](args)
        out["measured_utc"] = f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M}"
        out["command"] = ".venv/bin/python bench/bench_afva.py " + " ".join(sys.argv[1:])
        RESULTS.mkdir(exist_ok=True)
        tmp = RESULTS / f"{args.part}.json.tmp"
        tmp.write_text(json.dumps(out, indent=1))
        os.replace(tmp, RESULTS / f"{args.part}.json")
    if args.write:
        write_section(BENCHMARKS_MD, _section())
    if not args.part and not args.write:
        parser.error("give a part and/or --write")


if __name__ == "__main__":
    main()
