"""Shape and edge from focus on real-photo textures, rendered independently of the simulator (issue 12).

Run from the repository root::

    .venv/bin/python bench/bench_realtex.py            # all cases, prints the tables (about 3 min on 2 cores)
    .venv/bin/python bench/bench_realtex.py --quick    # one held-out texture per scene
    .venv/bin/python bench/bench_realtex.py --write    # and replaces its section of docs/benchmarks.md and
                                                       # draws docs/sff_calibration.png

Stacks come from bench/realtex_data.py (thin-lens defocus by depth layers, shot and read noise, 8 bit) over
scikit-image's photographs; the textures in ``realtex_data.TRAIN`` were used to tune the method, the others are
held out and reported apart. Per case:

- textbook: 9x9 Tenengrad mean, full-volume argmax, three-point Gaussian, every point valid
  (bench_focus.textbook_shape_from_focus); ``tb ok`` = its share of points within 2 Z steps of the truth;
  ``chance`` = the share a height drawn at random among the K slices would get (5 of K), which a textureless
  point's arbitrary peak also gets: on weak textures part of ``tb ok`` is luck, not measurement;
- ours (``shape_from_focus`` defaults): coverage, RMSE of valid points (Z steps), bad = share of valid points
  more than 2 steps off, ``vs tb`` = our valid points / the textbook's points within 2 steps (issue 12's
  goal: >= 0.9), ``kept`` = the share of the textbook's good points that we report valid, ``in 2σ`` = share of
  valid points within twice their ``uncertainty_um`` of the truth (goal 90-98 %);
- edge from focus: edge points (leaving out those within 3 px of a height jump, whose truth is undefined within
  the blur), share more than 2 steps off, RMSE (steps), and for the step its height from the medians of the edge
  heights more than 10 px either side, against 83 µm.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import realtex_data as data  # noqa: E402
from bench.bench_focus import textbook_shape_from_focus  # noqa: E402
from bench.benchdoc import BENCHMARKS_MD, publish  # noqa: E402
from processing.eff import edge_from_focus  # noqa: E402
from processing.sff import shape_from_focus  # noqa: E402

STEP_UM = 83.0


def near_jump(height_um: np.ndarray, px: int = 3) -> np.ndarray:
    """Pixels within ``px`` of a height jump of more than 2 Z steps between neighbours."""
    h = height_um.astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(h, kernel) - cv2.erode(h, kernel)) > 2 * data.DZ_UM
    return cv2.dilate(jump.astype(np.uint8), np.ones((2 * px + 1,) * 2, np.uint8)) > 0


def score_case(scene: str, texture: str, seed: int = 0, **options) -> dict:
    """All figures of one case (see the module docstring)."""
    sw = data.sweep(scene, texture, seed)
    truth, dz = sw.height_um, data.DZ_UM
    tb = textbook_shape_from_focus(sw.stack, sw.z_um)
    tb_ok = np.abs(tb - truth) <= 2 * dz
    # A height drawn at random among the slices lands within 2 steps of the truth this often (5 of K slices
    # inside the sweep): the share of the textbook's "good" points that chance alone explains.
    chance = float(np.mean(np.sum(np.abs(sw.z_um[:, None, None] - truth[None]) <= 2 * dz, axis=0) / sw.z_um.size))
    t0 = time.perf_counter()
    ours = shape_from_focus(sw.stack, sw.z_um, **options)
    t_ours = time.perf_counter() - t0
    valid = ours.valid
    err = (ours.depth_um - truth)[valid]
    # getattr: the same benchmark also scores code from before the uncertainty existed (the baseline)
    sigma = getattr(ours, "uncertainty_um", None)
    normalised = np.abs(err) / sigma[valid] if sigma is not None else np.zeros(0)
    out = dict(scene=scene, texture=texture, held_out=texture in data.HELD_OUT, slices=sw.z_um.size,
               tb_ok=float(tb_ok.mean()), chance=chance, coverage=float(valid.mean()),
               rmse=float(np.sqrt(np.mean((err / dz) ** 2))) if err.size else float("nan"),
               bad=float(np.mean(np.abs(err) > 2 * dz)) if err.size else 0.0,
               vs_tb=float(valid.sum() / max(tb_ok.sum(), 1)), kept=float(valid[tb_ok].mean()), t_ours=t_ours,
               normalised=normalised, in_2sigma=float(np.mean(normalised <= 2)) if normalised.size else None,
               scales=ours.options.get("scale_counts"))
    edges = edge_from_focus(sw.stack, sw.z_um)
    keep = ~near_jump(truth)[edges.rows, edges.cols]
    e_err = (edges.z_um - truth[edges.rows, edges.cols])[keep] / dz
    out.update(edge_points=int(keep.sum()), edge_bad=float(np.mean(np.abs(e_err) > 2)) if e_err.size else 0.0,
               edge_rmse=float(np.sqrt(np.mean(e_err**2))) if e_err.size else float("nan"), edge_in_2sigma=None)
    e_sigma = getattr(edges, "uncertainty_um", None)
    if e_sigma is not None and e_err.size:
        out["edge_in_2sigma"] = float(np.mean(np.abs(e_err) * dz <= 2 * e_sigma[edges.rows, edges.cols][keep]))
    if data.SCENES[scene][0] == "step":
        x, y = (np.asarray(a, np.float64) for a in (edges.cols, edges.rows))
        h, w = truth.shape
        side = (x - w / 2) * data.PX_UM + 0.3 * (y - h / 2) * data.PX_UM  # > 0 on the upper face
        gap = 10 * data.PX_UM * np.hypot(1.0, 0.3)
        high, low = side > gap, side < -gap
        out["step_um"] = float(np.median(edges.z_um[high]) - np.median(edges.z_um[low]))
    return out


def _fmt(v, spec):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _table(rows: list[dict], header: list[str], cells) -> list[str]:
    """Markdown rows ``scene | texture | cells(row)...``; training textures are marked."""
    lines = ["| " + " | ".join(["scene", "texture"] + header) + " |",
             "| --- | --- |" + " ---: |" * len(header)]
    for r in rows:
        tex = r["texture"] + ("" if r["held_out"] else " (train)")
        lines.append("| " + " | ".join([r["scene"], tex] + cells(r)) + " |")
    return lines


def _scales(counts: dict | None) -> str:
    """Shares of the frame measured at each scale of shape_from_focus (FocusResult.scale)."""
    if not counts:
        return "-"
    total = sum(counts.values())
    return " / ".join(f"{counts.get(name, 0) / total:.3f}" for name in ("fine", "coarse", "half", "half_coarse"))


def tables(rows: list[dict]) -> str:
    dense = _table(rows, ["K", "tb ok", "chance", "ours coverage", "vs tb", "kept", "RMSE (steps)", "bad > 2 steps",
                          "in 2σ", "measured by scale: fine / coarse / half / half coarse"],
                   lambda r: [str(r["slices"]), f"{r['tb_ok']:.3f}", f"{r['chance']:.2f}", f"{r['coverage']:.3f}",
                              f"{r['vs_tb']:.2f}",
                              f"{r['kept']:.3f}", _fmt(r["rmse"], ".3f"), f"{r['bad']:.4f}",
                              _fmt(r["in_2sigma"], ".3f"), _scales(r["scales"])])
    edges = _table(rows, ["edge points", "edge bad > 2 steps", "edge RMSE (steps)", "in 2σ", "step height (µm)"],
                   lambda r: [str(r["edge_points"]), f"{r['edge_bad']:.4f}", _fmt(r["edge_rmse"], ".3f"),
                              _fmt(r["edge_in_2sigma"], ".3f"), _fmt(r.get("step_um"), ".2f")])
    return "\n".join(dense + [""] + edges)


def plot_calibration(rows: list[dict], path: Path) -> None:
    """Share of valid points within k sigma of the truth against k, one line per held-out case, beside a
    Gaussian's ``erf(k / sqrt 2)``: the calibration curve of docs/processing.md."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.special import erf

    from processing.export import atomic_path

    k = np.linspace(0.0, 4.0, 81)
    fig, ax = plt.subplots(figsize=(7.0, 4.6), dpi=110)
    for r in rows:
        if r["held_out"] and r["normalised"].size >= 100:
            share = (r["normalised"][None, :] <= k[:, None]).mean(axis=1)
            ax.plot(k, share, lw=1.0, alpha=0.8, label=f"{r['scene'].split(',')[0][:22]} / {r['texture'][:12]}")
    ax.plot(k, erf(k / np.sqrt(2.0)), "k--", lw=2.0, label="Gaussian (ideal)")
    ax.axvline(2.0, color="grey", lw=0.8)
    ax.axhspan(0.90, 0.98, color="green", alpha=0.08)
    ax.set_xlabel("|error| / uncertainty_um (k)")
    ax.set_ylabel("share of valid points within k sigma")
    ax.set_title("SFF uncertainty calibration, held-out real-photo textures")
    ax.set_xlim(0, 4)
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="lower right", ncol=2)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one held-out texture per scene")
    parser.add_argument("--write", action="store_true", help="update the section of docs/benchmarks.md")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    rows = [score_case(scene, texture) for scene, texture, _ in data.cases(args.quick)]
    held = [r for r in rows if r["held_out"]]
    text = "\n".join([
        "## Z-sweep on real-photo textures (independent renderer, issue 12)",
        "",
        f"Command: `.venv/bin/python bench/bench_realtex.py{' --quick' if args.quick else ''} --write` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {time.perf_counter() - t0:.0f} s). "
        f"{len(rows)} cases, {len(held)} on held-out textures (never tuned on); textures marked (train) were "
        f"used for tuning. Renderer: bench/realtex_data.py ({data.SHAPE[0]} x {data.SHAPE[1]} px at "
        f"{data.PX_UM} µm, NA {data.NA}, Z step {data.DZ_UM} µm, 8 bit, shot + read noise).",
        "",
        tables(rows),
    ])
    publish(text, write=args.write)
    if args.write:
        plot_calibration(rows, BENCHMARKS_MD.parent / "sff_calibration.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
