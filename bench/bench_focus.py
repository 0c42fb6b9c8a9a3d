"""Z-sweep metrology speed: dense shape from focus and edge from focus on a seed-002-sized stack.

Run from the repository root::

    .venv/bin/python bench/bench_focus.py            # prints the table
    .venv/bin/python bench/bench_focus.py --write    # and replaces the focus section of docs/benchmarks.md

The stack is 35 x 576 x 768 uint8 (seed 002: 35 slices at 6 µm, 768 x 576 pixels), rendered by the simulator
(truncated pyramids, procedural texture). The baseline, a plain textbook implementation (Tenengrad, 9x9 box,
``argmax`` over the whole float focus volume, three-point Gaussian interpolation), runs in the same rounds as
the candidates, so the ratios hold whatever else the machine is doing. Peak memory is the largest total of
Python/numpy allocations during one call (tracemalloc).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.benchdoc import publish  # noqa: E402
from processing.eff import edge_from_focus  # noqa: E402
from processing.sff import shape_from_focus  # noqa: E402

def textbook_shape_from_focus(stack: np.ndarray, z_um: np.ndarray) -> np.ndarray:
    """The plain textbook pipeline, written the obvious way: the whole (K, H, W) float32 focus volume
    (Tenengrad, 9x9 box mean), ``argmax`` over it, three-point Gaussian interpolation on a uniform Z grid
    (Nayar & Nakagawa 1994). Peaks at the first or last slice are NaN. Heights in µm.

    This is the speed baseline; ``shape_from_focus`` with ``window=9, interp_step=1, refine=False,
    min_confidence=0, max_uncertainty_um=inf`` computes the same map slice by slice (tests/test_sff.py checks
    that they agree).
    """
    k_slices = stack.shape[0]
    volume = np.empty(stack.shape, np.float32)
    scale = 1.0 / 255.0**2
    for k, image in enumerate(stack):
        gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
        volume[k] = cv2.blur(gx * gx + gy * gy, (9, 9)) * np.float32(scale)
    index = np.argmax(volume, axis=0)
    kc = np.clip(index, 1, k_slices - 2)
    rows, cols = np.indices(index.shape)
    ln = [np.log(np.maximum(volume[kc + d, rows, cols], 1e-20)) for d in (-1, 0, 1)]
    den = 2.0 * (ln[0] - 2.0 * ln[1] + ln[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(den != 0, (ln[0] - ln[2]) / den, np.nan)
    dz = (z_um[-1] - z_um[0]) / (k_slices - 1)
    depth = z_um[kc] + offset * dz
    depth[(index == 0) | (index == k_slices - 1)] = np.nan
    return depth.astype(np.float32)


def make_stack(shape=(576, 768), n_slices: int = 35, dz_um: float = 6.0):
    from drivers.sim import MicroscopeOptics, render_focus_stack, surfaces

    optics = MicroscopeOptics(na=0.4, magnification=4.16)  # seed 002: NA 0.4, 0.83 µm pixels
    surf = surfaces.truncated_pyramids(shape, optics.px_um, height_um=150.0, pitch_um=250.0)
    z = -10.0 + np.arange(n_slices) * dz_um
    return render_focus_stack(surf, z, optics=optics, seed=0)


def peak_mib(fn) -> float:
    """Peak traced memory (MiB) of one call."""
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def interleaved(candidates: dict, repeats: int) -> dict[str, tuple[float, float, float]]:
    """Median wall time (s), median of the per-round ratio to the first candidate, and median CPU time (s).

    Every round runs all candidates back to back, so a burst of other work on the machine hits a round's
    baseline and candidates alike; the per-round ratio is what the other processes disturb least. The CPU
    time (this process, all threads) is what the call itself consumed: on an idle 2-core machine the wall time
    of a call that keeps both cores busy would be about half of it, that of a single-threaded call all of it.
    """
    for fn in candidates.values():
        fn()  # warm-up
    times = {name: [] for name in candidates}
    cpu = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, fn in candidates.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    base = times[next(iter(candidates))]
    return {name: (statistics.median(t), statistics.median(x / b for x, b in zip(t, base)),
                   statistics.median(cpu[name])) for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--write", action="store_true", help="update the focus section of docs/benchmarks.md")
    args = parser.parse_args(argv)

    load = os.getloadavg()[0]
    fs = make_stack()
    stack, z = fs.stack, fs.z_um
    frame_mib = stack[0].size * 4 / 2**20  # one float32 frame
    candidates = {
        "textbook SFF (9x9, full volume argmax, Gaussian)": lambda: textbook_shape_from_focus(stack, z),
        "shape_from_focus, textbook options (accumulator)": lambda: shape_from_focus(
            stack, z, window=9, interp_step=1, refine=False, min_confidence=0.0, max_uncertainty_um=float("inf")),
        "shape_from_focus, full pipeline (defaults)": lambda: shape_from_focus(stack, z),
        "edge_from_focus (defaults)": lambda: edge_from_focus(stack, z),
    }
    results = interleaved(candidates, args.repeats)
    memory = {name: peak_mib(fn) for name, fn in candidates.items()}
    lines = [
        "## Z-sweep metrology (shape from focus, edge from focus)",
        "",
        f"Command: `.venv/bin/python bench/bench_focus.py --write` ({args.repeats} interleaved rounds, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).",
        f"Stack: {stack.shape[0]} x {stack.shape[1]} x {stack.shape[2]} uint8 (seed 002's size), simulator "
        f"truncated pyramids. Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"OpenCV {cv2.__version__}, numpy {np.__version__}, load average {load:.1f} at the start "
        f"(other work on the machine slows every row alike; compare ratios). A float32 frame is "
        f"{frame_mib:.2f} MiB.",
        "",
        "| what | median wall time (s) | median ratio to textbook | median CPU time (s) | peak traced memory (MiB) "
        "| in float32 frames |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, (t, ratio, c) in results.items():
        m = memory[name]
        lines.append(f"| {name} | {t:.3f} | {ratio:.2f} | {c:.3f} | {m:.1f} | {m / frame_mib:.0f} |")
    lines += [
        "",
        "CPU time is this process's, all threads: the textbook runs on one core; shape_from_focus and",
        "edge_from_focus spread their slice loop over two threads.",
        "",
        "Goals (issue 3): full dense pipeline <= 0.15 s, EFF <= 0.05 s on this 2-core machine; (issue 12) dense",
        "<= 0.6x and EFF <= 0.3x the textbook's time in the same run. The peak memory of the streaming calls does",
        "not include the input stack (the caller's); the textbook's includes its K-slice float32 focus volume.",
    ]
    publish("\n".join(lines), write=args.write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
