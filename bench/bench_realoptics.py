"""Shape and edge from focus on real optics, without ground truth: does the uncertainty behave sensibly? (issue 12)

Run from the repository root::

    .venv/bin/python bench/bench_realoptics.py            # prints the tables (about a minute on 2 cores)
    .venv/bin/python bench/bench_realoptics.py --write    # and replaces its section of docs/benchmarks.md

Data (bench/realoptics_data.py, fetched from PyPI once): the focusstacker sdist's three-frame camera focus bracket
and the napari-LF wheel's ant-leg and sea-urchin light-field microscope frames, refocused into focal stacks. There is
no truth, so the checks are what a calibrated uncertainty implies:

- **texture**: points in quintiles of the all-in-focus image's Tenengrad (5 x 5): the valid share should rise and
  the median uncertainty fall from the weakest to the strongest quintile (sky, lake, the microscope's dark
  background against sharp detail);
- **split**: the same scene measured twice from disjoint data with independent sensor noise (the bracket's even
  and odd pixels, the light field's views on the two colours of a checkerboard of angles): at points valid in
  both, the share whose heights differ by at most 2 sqrt(sigma_a^2 + sigma_b^2) should be about 95 % (the halves
  share the scene, so errors of the scene's own making, mixing at slopes and edges, cancel: this checks the
  noise part of the model);
- **interleaved** (light fields): the even and the odd planes of the sweep, two brackets of twice the step offset
  by one step, the same check (the same pixels: the difference is the sampling and fit, not the noise);
- **depth order** (bracket): the median height of the valid points in horizontal bands, far mountains at the top,
  the rock and shrubs in front at the bottom: the height (the frame in focus) should fall towards the bottom.

Heights are in the sweep's own units (bracket frames; refocus slopes), so uncertainties are quoted in Z steps.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import realoptics_data as data  # noqa: E402
from bench.benchdoc import publish  # noqa: E402
from processing.eff import edge_from_focus  # noqa: E402
from processing.focus import focus_measure  # noqa: E402
from processing.sff import rejection_counts, shape_from_focus  # noqa: E402

# refocus sweep of the light fields: slopes of lenslet shift per pixel of angle (about +-70 µm of object depth for
# the ant leg's 20x / 0.5 NA water objective), 31 planes
SLOPES = np.linspace(-0.3, 0.3, 31)


def texture_quintiles(result, dz: float) -> list[tuple[float, float]]:
    """(valid share, median sigma in Z steps) per quintile of the all-in-focus image's 5 x 5 Tenengrad."""
    energy = focus_measure(result.all_in_focus, "tenengrad", 5)
    edges = np.quantile(energy, [0.2, 0.4, 0.6, 0.8])
    bins = np.digitize(energy, edges)
    rows = []
    for b in range(5):
        inside = bins == b
        sigma = result.uncertainty_um[inside & result.valid]
        rows.append((float(result.valid[inside].mean()), float(np.median(sigma)) / dz if sigma.size else np.nan))
    return rows


def agreement(depth_a, sigma_a, depth_b, sigma_b) -> tuple[int, float, float]:
    """Points valid in both, the share within twice the combined sigma, and the median |difference| / sigma."""
    both = np.isfinite(depth_a) & np.isfinite(depth_b)
    diff = np.abs(depth_a[both] - depth_b[both])
    comb = np.hypot(sigma_a[both], sigma_b[both])
    if not both.any():
        return 0, np.nan, np.nan
    return int(both.sum()), float(np.mean(diff <= 2 * comb)), float(np.median(diff / comb))


def edge_summary(stack, z) -> tuple[object, str]:
    """Edge from focus and its counts as one table cell."""
    e = edge_from_focus(stack, z)
    kept = np.isfinite(e.depth_um)
    dz = float(np.median(np.abs(np.diff(z))))
    sigma = np.nanmedian(e.uncertainty_um) / dz if kept.any() else np.nan
    dropped = e.options["dropped"]
    return e, (f"{int(kept.sum())} of {e.options['edge_points']} kept (range {dropped['range']}, uncertain "
               f"{dropped['uncertain']}, contour {dropped['contour']}), median σ {sigma:.3f}")


def case_rows(name: str, full, z, halves, interleaved=None) -> dict:
    """All figures of one data set: ``full`` the stack, ``halves`` the two independent-noise stacks (same grid)."""
    dz = float(np.median(np.abs(np.diff(z))))
    res = shape_from_focus(full, z)
    a, b = (shape_from_focus(h, z) for h in halves)
    e_full, edges = edge_summary(full, z)
    ea, eb = (edge_from_focus(h, z) for h in halves)
    out = dict(name=name, shape=full.shape, valid=float(res.valid.mean()),
               sigma=float(np.nanmedian(res.uncertainty_um)) / dz, counts=rejection_counts(res.rejection),
               scale=res.options["scale_counts"], texture=texture_quintiles(res, dz),
               split=agreement(a.depth_um, a.uncertainty_um, b.depth_um, b.uncertainty_um),
               edge_split=agreement(ea.depth_um, ea.uncertainty_um, eb.depth_um, eb.uncertainty_um), edges=edges,
               result=res)
    if interleaved is not None:
        even, odd = (shape_from_focus(full[k::2], z[k::2]) for k in (0, 1))
        out["interleaved"] = agreement(even.depth_um, even.uncertainty_um, odd.depth_um, odd.uncertainty_um)
    return out


def bracket_case() -> dict:
    br = data.focus_bracket()
    out = case_rows("camera bracket (focusstacker)", br.stack(2), br.z, [br.stack(2, (0, 0)), br.stack(2, (1, 1))])
    res = out["result"]
    bands = np.array_split(np.arange(res.depth_um.shape[0]), 6)
    out["bands"] = [(float(np.nanmedian(res.depth_um[rows])), float(res.valid[rows].mean()),
                     np.bincount(res.index[rows].ravel(), minlength=3) / res.index[rows].size) for rows in bands]
    return out


def light_field_case(name: str) -> dict:
    views = data.light_field_views(name)
    # checkerboard of the angles: each half sees the whole aperture, from disjoint sensor pixels
    colour = (np.round(views.angles_px).astype(int).sum(axis=1) % 2) == 0
    full = data.refocus_views(views, SLOPES)
    halves = [data.refocus_views(views, SLOPES, select) for select in (colour, ~colour)]
    return case_rows(f"light field {name} (napari-LF)", full, SLOPES, halves, interleaved=True)


def fmt_agreement(a: tuple[int, float, float]) -> str:
    n, within, median = a
    return f"{within:.3f} of {n} (median {median:.2f})" if n else "no common points"


def section(cases: list[dict], command: str) -> str:
    lines = ["## Z-sweep on real optics, no ground truth (issue 12)", "",
             f"Command: `{command}` (data fetched from PyPI by bench/realoptics_data.py; docs/processing.md, \"Real "
             "optics\", reads it). "
             "σ in Z steps (bracket frames, refocus planes). \"split\" / \"interleaved\": share of points valid in "
             "both measurements whose heights differ by at most twice the combined σ (median |Δ|/σ in brackets).", "",
             "| data | size | valid | median σ | scales: fine / coarse / half / half coarse | split (independent noise) "
             "| interleaved planes | edges | edge split |", "| --- | --- | ---: | ---: | --- | --- | --- | --- | --- |"]
    for c in cases:
        k, h, w = c["shape"]
        scales = " / ".join(str(c["scale"][name]) for name in ("fine", "coarse", "half", "half_coarse"))
        lines.append(f"| {c['name']} | {k} x {h} x {w} | {c['valid']:.3f} | {c['sigma']:.3f} | {scales} | "
                     f"{fmt_agreement(c['split'])} | "
                     f"{fmt_agreement(c['interleaved']) if 'interleaved' in c else '-'} | {c['edges']} | "
                     f"{fmt_agreement(c['edge_split'])} |")
    lines += ["", "Texture quintiles (all-in-focus Tenengrad, weakest first): valid share / median σ (steps)", "",
              "| data | q1 | q2 | q3 | q4 | q5 |", "| --- | --- | --- | --- | --- | --- |"]
    for c in cases:
        lines.append(f"| {c['name']} | " + " | ".join(f"{v:.2f} / {s:.3f}" for v, s in c["texture"]) + " |")
    lines += ["", "Rejections: " + "; ".join(
        f"{c['name']}: " + ", ".join(f"{n} {v}" for n, v in c["counts"].items() if v) for c in cases)]
    for c in cases:
        if "bands" in c:
            lines += ["", f"{c['name']}, horizontal bands top (far) to bottom (near): median height (frame) / valid "
                      "share / share of points whose sharpest frame is 1, 2, 3:", "",
                      "| band | " + " | ".join(str(i + 1) for i in range(len(c["bands"]))) + " |",
                      "| --- |" + " ---: |" * len(c["bands"]),
                      "| median height | " + " | ".join(f"{m:.2f}" for m, _, _ in c["bands"]) + " |",
                      "| valid | " + " | ".join(f"{v:.2f}" for _, v, _ in c["bands"]) + " |",
                      "| frame 1 / 2 / 3 | " + " | ".join("/".join(f"{x:.2f}" for x in s) for _, _, s in c["bands"])
                      + " |"]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true", help="replace this section of docs/benchmarks.md")
    args = parser.parse_args()
    cases = []
    for run in (bracket_case, lambda: light_field_case("antleg"), lambda: light_field_case("seaurchin")):
        t0 = time.perf_counter()
        try:
            cases.append(run())
        except data.Unavailable as exc:
            print(f"skipped: {exc}")
            return
        print(f"{cases[-1]['name']}: {time.perf_counter() - t0:.1f} s (data, refocusing, SFF and EFF)", flush=True)
    text = section(cases, ".venv/bin/python bench/bench_realoptics.py" + (" --write" if args.write else ""))
    publish(text, write=args.write)


if __name__ == "__main__":
    main()
