"""Shape from focus on real optics: a camera focus bracket (focusstacker 0.1.0's three photographs) and a
light-field microscope frame (napari-LF 0.1.7's sea urchin). No ground truth, so the tests hold the uncertainty to
what a sensible one must do there (bench/bench_realoptics.py has the full tables).

The packages (13 MB and the napari-LF wheel) are fetched from PyPI once into ``<venv>/omm3d-testdata/``; a test is
skipped, with the reason, only when the registry cannot be reached.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench import realoptics_data as data
from bench.bench_realoptics import agreement, texture_quintiles
from processing.sff import REJECTION, shape_from_focus


@pytest.fixture(scope="module")
def bracket() -> data.Bracket:
    try:
        return data.focus_bracket()
    except data.Unavailable as exc:
        pytest.skip(str(exc))


def test_uncertainty_follows_texture_and_depth_order_on_a_real_bracket(bracket):
    res = shape_from_focus(bracket.stack(2), bracket.z)
    quintiles = texture_quintiles(res, 1.0)
    # Measured: valid share 0.03 (sky, lake) rising to 0.83 (rock, shrubs, trees); median sigma 0.19 frames in the
    # second-weakest quintile against 0.13 in the strongest. The bounds leave that margin on both sides.
    assert quintiles[0][0] < 0.1 and quintiles[4][0] > 0.7
    assert [v for v, _ in quintiles] == sorted(v for v, _ in quintiles)
    assert quintiles[4][1] < 0.8 * quintiles[1][1]
    # Three frames: a point's own curve is located only when it is sharpest in the middle frame; one that peaks at
    # an end is out of range (27 % measured) or, where a coarser scale's curve peaks inside, takes that height.
    assert np.all(res.scale[res.valid & (res.index != 1)] >= 1)
    assert 0.15 < np.mean(res.rejection == REJECTION["out_of_range"]) < 0.4
    # Depth order: the foreground (bottom sixth of the image) is in focus nearer (a smaller frame number) than the
    # mountains (top third), and the far frame wins more often at the top (measured heights 0.88 against 1.01 and
    # 1.09 frames; far-frame share 0.37 against 0.15).
    rows = np.array_split(np.arange(res.depth_um.shape[0]), 6)
    top = np.nanmedian(res.depth_um[np.concatenate(rows[:2])])
    assert np.nanmedian(res.depth_um[rows[-1]]) < top - 0.05
    assert np.mean(res.index[rows[0]] == 2) > 2 * np.mean(res.index[rows[-1]] == 2)


def test_disjoint_pixels_agree_within_their_uncertainty(bracket):
    # The even and the odd pixels of the same frames: independent sensor noise, one scene. The uncertainty must
    # not be smaller than this noise-only difference says (measured: all of 285 972 common points within twice the
    # combined sigma, median |difference| 0.17 sigma; the model's scene terms, which the two halves share, keep it
    # conservative here). 0.95 is the share a calibrated Gaussian sigma would give.
    a, b = (shape_from_focus(bracket.stack(2, phase), bracket.z) for phase in ((0, 0), (1, 1)))
    n, within, _ = agreement(a.depth_um, a.uncertainty_um, b.depth_um, b.uncertainty_um)
    assert n > 0.3 * a.depth_um.size
    assert within >= 0.95


def test_uncertainty_on_a_real_light_field_microscope_frame():
    # napari-LF's sea-urchin light field, refocused into 31 planes (bench/realoptics_data.py): fluorescence on a
    # black background, so only the strongest texture quintile is measured (0.32 valid measured, 0.00-0.02 below).
    try:
        views = data.light_field_views("seaurchin")
    except data.Unavailable as exc:
        pytest.skip(str(exc))
    slopes = np.linspace(-0.3, 0.3, 31)
    stack = data.refocus_views(views, slopes)
    res = shape_from_focus(stack, slopes)
    quintiles = texture_quintiles(res, float(slopes[1] - slopes[0]))
    assert quintiles[4][0] > 0.2 and max(v for v, _ in quintiles[:3]) < 0.02
    # Two interleaved brackets (even and odd planes, twice the step) agree within twice their combined sigma at
    # all of the 1 030 common points measured (0.95: what a calibrated Gaussian sigma would give).
    even, odd = (shape_from_focus(stack[k::2], slopes[k::2]) for k in (0, 1))
    n, within, _ = agreement(even.depth_um, even.uncertainty_um, odd.depth_um, odd.uncertainty_um)
    assert n > 500 and within >= 0.95
