"""Simulator benchmark: time to render a focus-stack slice (768x576) and an elemental-image frame (2456x2058).

Run: ``.venv/bin/python bench/bench_sim.py``; writes the "Simulator" section of docs/benchmarks.md (``--no-write``
prints only). Each time is the median of ``--repeats`` runs, reported with the median ratio to a baseline timed
back to back with it in every repeat: one ``cv2.GaussianBlur`` (sigma 2 px) of a float32 frame of the same size,
so the ratios stay comparable on a loaded or a different machine. Targets (issue 2): slice < 50 ms, EI frame < 1 s on 2 cores.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from benchdoc import publish  # noqa: E402

from drivers.sim import MicroscopeOptics, SensorModel, Vibration, surfaces  # noqa: E402
from drivers.sim.filters import shift_image  # noqa: E402
from drivers.sim.mla import MlaOptics  # noqa: E402


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def versus_baseline(fn, baseline, repeats: int) -> tuple[float, float, float]:
    """Median ms of ``fn`` and of ``baseline``, and the median of their per-repeat ratio.

    The two are timed back to back in every repeat, so a load spike from other processes hits both and the ratio
    stays comparable on a busy machine.
    """
    fn(), baseline()  # warm-up: first-call allocations and OpenCV's thread pool
    pairs = [(timed(fn), timed(baseline)) for _ in range(repeats)]
    return (1e3 * statistics.median(p[0] for p in pairs), 1e3 * statistics.median(p[1] for p in pairs),
            statistics.median(p[0] / p[1] for p in pairs))


def blur_baseline(shape: tuple[int, int]):
    img = np.random.default_rng(0).random(shape, dtype=np.float32)
    return lambda: cv2.GaussianBlur(img, (0, 0), 2.0)


def bench_slices(repeats: int) -> list[tuple[str, float, float, float]]:
    """One slice of a seed-002-like sweep (35 slices, 3 µm steps, 100 µm of relief), noise and jitter included."""
    optics, sensor = MicroscopeOptics(), SensorModel()
    shape = (576, 768)
    rng = np.random.default_rng(0)
    vibration = Vibration(0.5, seed=1)
    baseline = blur_baseline(shape)
    rows = []
    for name, surface in (
        ("pyramids 100 µm", surfaces.truncated_pyramids(shape, optics.px_um, height_um=100.0, pitch_um=180.0)),
        ("spherical cap 100 µm", surfaces.spherical_cap(shape, optics.px_um, radius_um=300.0, height_um=100.0)),
        ("ball and wire 120 µm", surfaces.ball_and_wire(shape, optics.px_um)),
    ):
        def one_slice(renderer=optics.renderer(surface), z_sweep=iter(np.tile(np.arange(0.0, 105.0, 3.0), 1000)),
                      t=iter(np.arange(0.0, 1e4, 0.05))) -> None:
            irradiance = renderer.render(next(z_sweep))
            sensor.expose(shift_image(irradiance, *vibration.offsets_px(next(t))), rng)

        rows.append((f"focus slice 768x576, {name}", *versus_baseline(one_slice, baseline, repeats)))
    return rows


def bench_ei(repeats: int) -> list[tuple[str, float, float, float]]:
    """A full-sensor elemental-image frame (seed 001 Table 1), at a new stage height and at the same one."""
    optics, sensor = MlaOptics(), SensorModel(bit_depth=12)
    shape = (2058, 2456)
    rng = np.random.default_rng(0)
    surface = surfaces.truncated_pyramids(shape, optics.px_um, height_um=100.0, pitch_um=400.0,
                                          texture_scale_um=12.0)
    renderer = optics.renderer(surface)
    z_sweep = iter(np.tile(np.arange(0.0, 100.0, 5.0), 1000))
    baseline = blur_baseline(shape)
    fresh = versus_baseline(lambda: sensor.expose(renderer.render_view(next(z_sweep), (0.3, -0.2)), rng), baseline,
                            repeats)
    same = versus_baseline(lambda: sensor.expose(renderer.render_view(50.0, (0.3, -0.2)), rng), baseline, repeats)
    return [("EI frame 2456x2058, new stage height", *fresh), ("EI frame 2456x2058, same stage height", *same)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2, help="OpenCV threads (this machine has 2 cores)")
    parser.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)

    slices = bench_slices(args.repeats)
    ei = bench_ei(max(3, args.repeats // 3))

    lines = [
        "## Simulator",
        "",
        f"Command: `.venv/bin/python bench/bench_sim.py --repeats {args.repeats} --threads {args.threads}` "
        f"({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
        f"OpenCV threads {args.threads}). Median times; ratio = median of time / baseline, the two timed back to "
        "back in every repeat, the baseline being one `cv2.GaussianBlur` (sigma 2 px) of a float32 frame of the "
        "same size.",
        "",
        "| what | time (ms) | baseline (ms) | ratio | target |",
        "| --- | ---: | ---: | ---: | --- |",
    ]
    for name, ms, base, ratio in slices:
        lines.append(f"| {name} (render + noise + jitter) | {ms:.1f} | {base:.2f} | {ratio:.0f} | < 50 ms |")
    for name, ms, base, ratio in ei:
        lines.append(f"| {name} (ray cast + noise) | {ms:.0f} | {base:.1f} | {ratio:.0f} | < 1000 ms |")
    publish("\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
