"""Micro-lens grid calibration from a white (flat-field) image.

The white image of a micro-lens array (MLA) is a lattice of bright lenslet images. The grid is found in three
stages:

1. *Lattice guess from the spectrum.* The two primitive spatial frequencies of the lattice are the strongest
   short peaks of the power spectrum of a central crop (sub-bin by a parabola through the log magnitude); their
   inverse is the real-space basis, and the phase of the spectrum at those frequencies fixes the offset.
2. *Per-lenslet centres.* Each lenslet's centre is the point about which its image is symmetric, found with a
   Gaussian-weighted centroid iterated by Newton steps (the gain of the centroid with respect to the window
   position is measured once for all lenslets). Vignetting is divided out first so that the slow fall-off of
   intensity across a lenslet does not pull its centroid.
3. *Lattice fit.* ``centre = offset + basis @ (i, j)`` is fitted by least squares to the measured centres with
   outlier rejection, first near the image centre, then over the whole image. The reported ``centers_px`` are
   the fitted lattice positions, which average the noise of thousands of lenslets; the per-lenslet measurements
   and their residuals are kept for diagnosis.

References
----------
.. [1] C. Hahne, A. Aggoun, "PlenoptiCam v1.0: A light-field imaging framework", IEEE Trans. Image Process. 30
       (2021) 6757-6771 (centroid detection and grid regularisation of the micro-image centres).
.. [2] D. G. Dansereau, O. Pizarro, S. B. Williams, "Decoding, calibration and rectification for lenselet-based
       plenoptic cameras", CVPR 2013 (lenslet grid model from a white image).
.. [3] S. Gao, C. F. Cheung, "Autostereoscopic 3D measurement based on adaptive focus volume aggregation",
       Sensors 23 (2023) 9419, Sect. 2.1 (calibration and trimming of the elemental images).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

PACKINGS = ("rectangular", "hexagonal")
FORMAT_VERSION = 1

# A Gaussian window of sigma = pitch/4 sees the lenslet's edges (which carry the position information) and is
# below 3e-4 at the neighbouring lenslets.
_WINDOW_SIGMA_PER_PITCH = 0.25
# Patch half-size in pitches: the window has fallen to exp(-8) there, so truncating it costs no symmetry.
_PATCH_HALF_PER_PITCH = 1.0
_NEWTON_STEPS = 4


@dataclass(frozen=True)
class LensletGrid:
    """Micro-lens grid of one sensor, as found by :func:`calibrate_grid`.

    Attributes
    ----------
    centers_px
        (N, 2) float64 lenslet-image centres (x, y) in sensor pixels (pixel centres at integers), from the fitted
        lattice. Every lattice site whose lenslet image lies wholly on the sensor is listed, lit or not.
    indices
        (N, 2) int lattice index (i, j): ``centers_px[n] = offset_px + basis_px @ indices[n]``. (0, 0) is the
        lenslet nearest the image centre; i runs along the basis vector nearest +x, j along the other one.
    basis_px
        (2, 2) float64, columns a1, a2: the lattice vectors in pixels.
    offset_px
        (2,) float64 centre of lenslet (0, 0).
    pitch_px
        Mean length of the two basis vectors.
    rotation_rad
        Angle of a1 against the sensor's +x axis (image y pointing down), in (-pi/4, pi/4] for rectangular and
        (-pi/6, pi/6] for hexagonal packing.
    packing
        ``'rectangular'`` or ``'hexagonal'``.
    image_shape
        (H, W) of the white image.
    lit
        (N,) bool, False for dark lenslets (dead, or outside the illuminated field); they are not used in the fit.
    measured_px
        (N, 2) float64 centre measured on the lenslet alone, NaN where not lit.
    residual_rms_px
        RMS distance between measured and fitted centres over the lenslets used in the fit.
    n_fit
        Number of lenslets used in the final fit.
    distortion_px, index_scale
        (M, 2) coefficients of the distortion monomials ``u^a v^b`` (2 <= a + b <= degree, ordered by degree,
        then by the power of v) of the scaled index ``(u, v) = (i, j) / index_scale``.
    """

    centers_px: np.ndarray
    indices: np.ndarray
    basis_px: np.ndarray
    offset_px: np.ndarray
    pitch_px: float
    rotation_rad: float
    packing: str
    image_shape: tuple[int, int]
    lit: np.ndarray
    measured_px: np.ndarray
    residual_rms_px: float
    n_fit: int
    distortion_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    index_scale: float = 1.0
    options: dict[str, Any] = field(default_factory=dict)

    def positions(self, indices: np.ndarray) -> np.ndarray:
        """Centres (M, 2) of the lattice sites ``indices`` (M, 2) under the fitted model, listed or not."""
        return lattice_positions(np.asarray(indices), self.offset_px, self.basis_px, self.distortion_px,
                                 self.index_scale)

    @property
    def residuals_px(self) -> np.ndarray:
        """(N, 2) measured minus fitted centre, NaN where not lit."""
        return self.measured_px - self.centers_px

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (lists, floats, str): ``json.dumps(grid.to_dict())`` round-trips via :meth:`from_dict`.

        NaN in ``measured_px`` is written as ``None``.
        """
        measured = [[None if not np.isfinite(v) else float(v) for v in row] for row in self.measured_px]
        return {
            "format": "omm3d.lenslet_grid", "version": FORMAT_VERSION,
            "packing": self.packing, "pitch_px": float(self.pitch_px), "rotation_rad": float(self.rotation_rad),
            "basis_px": self.basis_px.tolist(), "offset_px": self.offset_px.tolist(),
            "image_shape": [int(s) for s in self.image_shape], "indices": self.indices.tolist(),
            "centers_px": self.centers_px.tolist(), "lit": self.lit.tolist(), "measured_px": measured,
            "residual_rms_px": float(self.residual_rms_px), "n_fit": int(self.n_fit),
            "distortion_px": self.distortion_px.tolist(), "index_scale": float(self.index_scale),
            "options": self.options,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LensletGrid:
        """Inverse of :meth:`to_dict`; raises ``ValueError`` for another format or a newer version."""
        if data.get("format") != "omm3d.lenslet_grid":
            raise ValueError(f"format must be 'omm3d.lenslet_grid', got {data.get('format')!r}")
        if not isinstance(data.get("version"), int) or data["version"] > FORMAT_VERSION:
            raise ValueError(f"version {data.get('version')!r} not supported (this reads <= {FORMAT_VERSION})")
        measured = np.array([[np.nan if v is None else v for v in row] for row in data["measured_px"]], float)
        return cls(
            centers_px=np.asarray(data["centers_px"], float).reshape(-1, 2),
            indices=np.asarray(data["indices"], int).reshape(-1, 2),
            basis_px=np.asarray(data["basis_px"], float), offset_px=np.asarray(data["offset_px"], float),
            pitch_px=float(data["pitch_px"]), rotation_rad=float(data["rotation_rad"]), packing=data["packing"],
            image_shape=tuple(data["image_shape"]), lit=np.asarray(data["lit"], bool),
            measured_px=measured.reshape(-1, 2), residual_rms_px=float(data["residual_rms_px"]),
            n_fit=int(data["n_fit"]), distortion_px=np.asarray(data["distortion_px"], float).reshape(-1, 2),
            index_scale=float(data["index_scale"]), options=dict(data.get("options", {})),
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write the grid as JSON, atomically (temporary file in the same folder, then ``os.replace``)."""
        path = os.fspath(path)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", prefix=".grid-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(self.to_dict(), f)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path: str | os.PathLike) -> LensletGrid:
        """Read a grid written by :meth:`save`."""
        with open(path) as f:
            return cls.from_dict(json.load(f))


def check_frame(image: Any, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Return ``image`` as a 2-D array, or raise ``ValueError`` naming ``name``."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        raise ValueError(f"{name} must be 2-D (H, W), got shape {image.shape}")
    if image.dtype.kind not in "uif" or image.dtype == np.bool_:
        raise ValueError(f"{name} must be an integer or float image, got dtype {image.dtype}")
    if shape is not None and image.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {image.shape}")
    if image.dtype.kind == "f" and not np.isfinite(image).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return image


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not value > 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


def _check_fraction(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not 0.0 <= float(value) < 1.0:
        raise ValueError(f"{name} must be a number in [0, 1), got {value!r}")
    return float(value)


def _peak_offset(m: float, a: float, b: float) -> float:
    """Vertex of the parabola through (-1, a), (0, m), (1, b) of log magnitudes."""
    den = a - 2.0 * m + b
    return 0.0 if den >= 0 else float(np.clip(0.5 * (a - b) / den, -0.5, 0.5))


def _spectral_lattice(img: np.ndarray, pitch_range_px: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Reciprocal basis K (rows k1, k2, cycles/px) and phases of a lattice from the spectrum of a central crop."""
    h, w = img.shape
    n = int(min(h, w, 1024))
    y0, x0 = (h - n) // 2, (w - n) // 2
    crop = img[y0:y0 + n, x0:x0 + n].astype(np.float64)
    win = np.outer(np.hanning(n), np.hanning(n))
    crop = (crop - crop.mean()) * win
    # Only the band of pitches asked for (plus a rim for the peak test) is searched.
    half = min(n // 2, int(np.ceil(n / pitch_range_px[0])) + 3)
    lo = n // 2 - half
    mag = np.abs(np.fft.fftshift(np.fft.fft2(crop)))[lo:n // 2 + half, lo:n // 2 + half]
    logm = np.log(mag + 1e-12)
    fy, fx = np.meshgrid(np.arange(lo, n // 2 + half) - n // 2, np.arange(lo, n // 2 + half) - n // 2,
                         indexing="ij")
    rad = np.hypot(fx, fy) / n
    band = (rad >= 1.0 / pitch_range_px[1]) & (rad <= 1.0 / pitch_range_px[0]) \
        & ((fy > 0) | ((fy == 0) & (fx > 0)))
    peaks = band & (mag == ndimage.maximum_filter(mag, size=5))
    rows, cols = np.nonzero(peaks)
    if rows.size < 2:
        raise ValueError("white shows no lattice in pitch_range_px: no spectral peaks found")
    strength = mag[rows, cols]
    # Noise alone tops its median by a few times over a million bins; a lattice by orders of magnitude.
    if strength.max() < 20.0 * float(np.median(mag[band])):
        raise ValueError("white shows no lattice in pitch_range_px: no spectral peak stands out of the noise")
    strong = strength >= 0.25 * strength.max()
    rows, cols = rows[strong], cols[strong]
    # Sub-bin frequencies: the harmonics are longer than the primitive vectors, so take the shortest strong peak
    # and the shortest strong one clearly off its line.
    k = []
    m = mag.shape[0]
    for r, c in zip(rows, cols):
        dr = _peak_offset(logm[r, c], logm[r - 1, c], logm[r + 1, c]) if 0 < r < m - 1 else 0.0
        dc = _peak_offset(logm[r, c], logm[r, c - 1], logm[r, c + 1]) if 0 < c < m - 1 else 0.0
        k.append((float(fx[r, c] + dc) / n, float(fy[r, c] + dr) / n))
    k = np.array(k)
    order = np.argsort(np.hypot(k[:, 0], k[:, 1]))
    k1 = k[order[0]]
    k2 = None
    for idx in order[1:]:
        cand = k[idx]
        sin = abs(k1[0] * cand[1] - k1[1] * cand[0]) / (np.hypot(*k1) * np.hypot(*cand))
        if sin > 0.5:
            k2 = cand
            break
    if k2 is None:
        raise ValueError("white shows no two-dimensional lattice: only collinear spectral peaks found")
    kmat = np.array([k1, k2])
    # Phases at the exact frequencies, by separable direct sums over the crop in global pixel coordinates.
    ys = np.arange(y0, y0 + n, dtype=np.float64)
    xs = np.arange(x0, x0 + n, dtype=np.float64)
    phases = np.empty(2)
    for m, (kx, ky) in enumerate(kmat):
        ey = np.exp(-2j * np.pi * ky * ys)
        ex = np.exp(-2j * np.pi * kx * xs)
        phases[m] = np.angle(ey @ crop @ ex)
    return kmat, phases


def _reduce_basis(basis: np.ndarray) -> np.ndarray:
    """Lagrange-Gauss reduced basis (shortest vectors, angle in [60, 90] deg), a1 nearest +x, a2 with y > 0."""
    a, b = basis[:, 0].copy(), basis[:, 1].copy()
    for _ in range(32):
        if a @ a > b @ b:
            a, b = b, a
        mu = round(float(a @ b) / float(a @ a))
        if mu == 0:
            break
        b = b - mu * a
    # Among +-a, +-b (and, for a hexagonal lattice, +-(a+b) or +-(a-b)) pick the vector nearest +x.
    third = a + b if np.hypot(*(a + b)) < np.hypot(*(a - b)) else a - b
    cands = [v for v in (a, b, third) if abs(np.hypot(*v) - np.hypot(*a)) < 0.1 * np.hypot(*a)]
    cands = cands + [-v for v in cands]
    a1 = max(cands, key=lambda v: v[0] / np.hypot(*v))
    # a2: the shortest of the others, not collinear, pointing down (+y).
    others = [v for v in (a, b, third, -a, -b, -third)
              if abs(a1[0] * v[1] - a1[1] * v[0]) > 0.5 * np.hypot(*a1) * np.hypot(*v)]
    others.sort(key=lambda v: (round(np.hypot(*v) / np.hypot(*a1), 2), -v[1]))
    a2 = others[0] if others[0][1] > 0 else -others[0]
    return np.column_stack([a1, a2])


class _Centroider:
    """Vectorised symmetric-centre measurement of many lenslet images, one patch per lenslet."""

    def __init__(self, img: np.ndarray, pitch_px: float, c0: np.ndarray):
        self.sigma = np.float32(_WINDOW_SIGMA_PER_PITCH * pitch_px)
        r = self.r = int(np.ceil(_PATCH_HALF_PER_PITCH * pitch_px))
        off = np.arange(-r, r + 1)
        self.off = off.astype(np.float32)
        padded = np.pad(img, r + 2)  # zeros past the border: outside is dark
        base = np.rint(c0).astype(np.int64)
        windows = np.lib.stride_tricks.sliding_window_view(padded, (2 * r + 1, 2 * r + 1))
        self.patches = windows[base[:, 1] + 2, base[:, 0] + 2]
        self.base = base.astype(np.float32)
        self.c0 = c0.astype(np.float32)

    def _moments(self, patches: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Window-weighted sum and centroid offset (relative to c) of each patch."""
        rel_x = self.base[:, 0:1] + self.off[None, :] - c[:, 0:1]
        rel_y = self.base[:, 1:2] + self.off[None, :] - c[:, 1:2]
        wx = np.exp(-0.5 * (rel_x / self.sigma) ** 2)
        wy = np.exp(-0.5 * (rel_y / self.sigma) ** 2)
        cols = np.matmul(patches, np.stack([wx, wx * rel_x], axis=2))  # (N, rows, 2): window along x applied
        s0 = np.einsum("ny,ny->n", cols[:, :, 0], wy)
        sx = np.einsum("ny,ny->n", cols[:, :, 1], wy)
        sy = np.einsum("ny,ny->n", cols[:, :, 0], wy * rel_y)
        s0s = np.where(s0 > 0, s0, 1.0)
        return s0, np.column_stack([sx / s0s, sy / s0s])

    def brightness(self) -> np.ndarray:
        """Window-weighted brightness of each lenslet."""
        return self._moments(self.patches, self.c0)[0]

    def measure(self, grad: np.ndarray) -> np.ndarray:
        """Symmetric centres (N, 2) of the lenslets.

        ``grad`` (N, 2) is the relative intensity gradient (1/px) of the illumination at each lenslet; it is
        divided out of the patch, since a ramp across the lenslet would pull its centroid uphill.
        """
        g32 = grad.astype(np.float32)
        ux = self.base[:, 0:1] + self.off[None, :] - self.c0[:, 0:1]
        uy = self.base[:, 1:2] + self.off[None, :] - self.c0[:, 1:2]
        ramp = 1.0 + g32[:, 0, None, None] * ux[:, None, :] + g32[:, 1, None, None] * uy[:, :, None]
        patches = self.patches / np.maximum(ramp, np.float32(0.1))
        c = self.c0.copy()
        _, d = self._moments(patches, c)
        # The centroid moves by less than the window (gain G < 1); one global G, measured by moving every window
        # by eps, turns the fixed-point iteration into Newton steps. d(c) = G (t - c).
        eps = np.float32(0.25)
        g = np.empty((2, 2))
        for axis in range(2):
            shifted = c.copy()
            shifted[:, axis] += eps
            g[:, axis] = np.median((d - self._moments(patches, shifted)[1]) / eps, axis=0)
        ginv = np.linalg.inv(g).astype(np.float32)
        lo, hi = self.base - self.r / 2, self.base + self.r / 2
        for _ in range(_NEWTON_STEPS):
            c = np.clip(c + d @ ginv.T, lo, hi)
            _, d = self._moments(patches, c)
        return c.astype(np.float64)


def _sites(offset: np.ndarray, basis: np.ndarray, shape: tuple[int, int], margin: float) -> np.ndarray:
    """All lattice indices whose centre lies at least ``margin`` px inside the image."""
    h, w = shape
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float) - offset
    ij = corners @ np.linalg.inv(basis).T
    lo, hi = np.floor(ij.min(axis=0)) - 1, np.ceil(ij.max(axis=0)) + 1
    i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="xy")
    idx = np.column_stack([i.ravel(), j.ravel()]).astype(np.int64)
    c = offset + idx @ basis.T
    inside = (c[:, 0] >= margin) & (c[:, 0] <= w - 1 - margin) & (c[:, 1] >= margin) & (c[:, 1] <= h - 1 - margin)
    return idx[inside]


def _n_terms(degree: int) -> int:
    """Number of monomials u^a v^b with 2 <= a + b <= degree."""
    return sum(d + 1 for d in range(2, degree + 1))


def _monomials(idx: np.ndarray, degree: int, index_scale: float) -> np.ndarray:
    """(N, M) monomials of the scaled index (u, v) = idx / index_scale of total degree 2..degree."""
    u, v = (idx.astype(np.float64) / index_scale).T
    cols = [u ** (d - b) * v ** b for d in range(2, degree + 1) for b in range(d + 1)]
    return np.column_stack(cols) if cols else np.zeros((len(idx), 0))


def lattice_positions(idx: np.ndarray, offset: np.ndarray, basis: np.ndarray, distortion: np.ndarray,
                      index_scale: float) -> np.ndarray:
    """Centres (N, 2) of lattice sites ``idx``: ``offset + basis @ idx`` plus the polynomial distortion terms."""
    degree = next(d for d in range(1, 16) if _n_terms(d) == len(distortion))
    return offset + idx @ basis.T + _monomials(idx, degree, index_scale) @ distortion


def _fit_lattice(idx: np.ndarray, c: np.ndarray, degree: int, index_scale: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares lattice (offset, basis, distortion) with iterative outlier rejection, and the inlier mask."""
    design = np.column_stack([np.ones(len(idx)), idx.astype(np.float64), _monomials(idx, degree, index_scale)])
    use = np.ones(len(idx), bool)
    for _ in range(5):
        coef, *_ = np.linalg.lstsq(design[use], c[use], rcond=None)
        res = np.hypot(*(c - design @ coef).T)
        # For Gaussian scatter the median distance is 1.18 sigma: 4.5 medians is a ~5 sigma cut.
        thr = max(4.5 * float(np.median(res[use])), 1e-3)
        new = res <= thr
        if np.array_equal(new, use):
            break
        use = new
    return coef[0], coef[1:3].T, coef[3:], use


def _select_lattice(idx: np.ndarray, c: np.ndarray, max_degree: int, index_scale: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The lattice fit of the degree (1..max_degree) with the lowest Bayesian information criterion.

    A small array cannot tell a cubic distortion from noise: the criterion keeps the extra terms only where the
    residuals drop by more than their number of parameters explains.
    """
    best, best_bic = None, np.inf
    for degree in range(1, max_degree + 1):
        fit = _fit_lattice(idx, c, degree, index_scale)
        inl = fit[3]
        res = c[inl] - lattice_positions(idx[inl], *fit[:3], index_scale)
        n = 2 * int(inl.sum())
        # Each rejected point is charged as if it had the inlier variance times the cut, so a degree cannot win
        # by rejecting more points.
        rss = float(np.sum(res ** 2)) + (len(idx) - inl.sum()) * 2 * 4.5 ** 2 * float(np.mean(res ** 2))
        bic = n * np.log(rss / n + 1e-30) + 2 * (3 + _n_terms(degree)) * np.log(n)
        if bic < best_bic:
            best, best_bic = fit, bic
    return best


def _local_median(values: np.ndarray, idx: np.ndarray, size: int = 5) -> np.ndarray:
    """Median of ``values`` over the size x size lattice neighbourhood of each site (missing sites count as 0)."""
    ij = idx - idx.min(axis=0)
    grid = np.zeros(tuple(ij.max(axis=0)[::-1] + 1))
    grid[ij[:, 1], ij[:, 0]] = values
    return ndimage.median_filter(grid, size=size, mode="constant")[ij[:, 1], ij[:, 0]]


def _relative_gradient(values: np.ndarray, idx: np.ndarray, ok: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(N, 2) gradient of ``values`` over the lattice divided by the value, in 1/px (x, y).

    Central differences between lit neighbours, one-sided where a neighbour is missing, 0 where both are.
    """
    ij = idx - idx.min(axis=0)
    grid = np.full(tuple(ij.max(axis=0)[::-1] + 3), np.nan)
    grid[ij[:, 1] + 1, ij[:, 0] + 1] = np.where(ok, values, np.nan)
    r, c = ij[:, 1] + 1, ij[:, 0] + 1
    dn = np.zeros((len(idx), 2))
    for axis, (dr, dc) in enumerate(((0, 1), (1, 0))):
        fwd, bwd, mid = grid[r + dr, c + dc], grid[r - dr, c - dc], values
        both = np.isfinite(fwd) & np.isfinite(bwd)
        d = np.where(both, 0.5 * (fwd - bwd), np.where(np.isfinite(fwd), fwd - mid,
                                                        np.where(np.isfinite(bwd), mid - bwd, 0.0)))
        dn[:, axis] = d / np.where(mid > 0, mid, np.inf)
    # d/dx = A^-T d/dn, with n = A^-1 (x - offset).
    return dn @ np.linalg.inv(basis)


def _packing_of(basis: np.ndarray) -> str | None:
    cos = float(basis[:, 0] @ basis[:, 1]) / float(np.linalg.norm(basis[:, 0]) * np.linalg.norm(basis[:, 1]))
    if abs(cos) < 0.2:
        return "rectangular"
    if abs(abs(cos) - 0.5) < 0.12:
        return "hexagonal"
    return None


def calibrate_grid(white: np.ndarray, *, dark: np.ndarray | None = None, packing: str = "auto",
                   pitch_range_px: tuple[float, float] = (4.0, 200.0), margin_px: float | None = None,
                   dark_fraction: float = 0.1, dead_fraction: float = 0.5,
                   max_distortion_degree: int = 3) -> LensletGrid:
    """Find the micro-lens grid in a white (flat-field) image.

    Parameters
    ----------
    white : (H, W) ndarray, integer or float
        Image of a uniformly lit, featureless target through the MLA (a "white" or radiometry frame). Averaging a
        few frames lowers the noise but is not needed.
    dark : (H, W) ndarray, optional
        Dark frame (same exposure, no light), subtracted first.
    packing : {'auto', 'rectangular', 'hexagonal'}
        Expected packing; 'auto' takes what the lattice shows. A stated packing that the image contradicts
        raises ``ValueError``.
    pitch_range_px : (float, float)
        Smallest and largest pitch in pixels to look for.
    margin_px : float, optional
        Lattice sites closer than this to the image border are left out; default half a pitch (a lenslet image
        cut by the border is not listed).
    dark_fraction : float in [0, 1)
        Lenslets dimmer than this fraction of the 95th-percentile lenslet are dark (outside the illuminated
        field) and are not used in the fit.
    dead_fraction : float in [0, 1)
        Lenslets dimmer than this fraction of the median of their 5 x 5 lattice neighbourhood are dead.
    max_distortion_degree : int, 1 to 5
        Highest total degree of the polynomial in the lattice index added to the affine lattice, for the
        distortion of relay optics and MLA (real arrays show up to a pixel of it, see ``docs/lightfield.md``).
        The degree used is chosen by the Bayesian information criterion; 1 forces a pure affine lattice.

    Returns
    -------
    LensletGrid
        ``centers_px`` (N, 2, x then y), ``pitch_px``, ``rotation_rad``, ``packing``, the lattice
        (``basis_px``, ``offset_px``, ``indices``) and the fit diagnostics (``measured_px``, ``lit``,
        ``residual_rms_px``).

    Raises
    ------
    ValueError
        For an image that is not 2-D numeric and finite, a ``dark`` of another shape, an option out of range, an
        image smaller than three pitches, or an image that shows no rectangular or hexagonal lattice.

    References
    ----------
    Spectral lattice guess and centroid-plus-grid-fit refinement after [1]_ and [2]_; the calibration step of
    seed 001 ([3]_, Sect. 2.1).
    """
    check_frame(white, "white")
    img = white.astype(np.float32)
    if dark is not None:
        img = img - check_frame(dark, "dark", white.shape).astype(np.float32)
    if packing not in ("auto",) + PACKINGS:
        raise ValueError(f"packing must be 'auto', 'rectangular' or 'hexagonal', got {packing!r}")
    try:
        p_lo, p_hi = (float(v) for v in pitch_range_px)
    except (TypeError, ValueError):
        raise ValueError(f"pitch_range_px must be two numbers (min, max), got {pitch_range_px!r}") from None
    if not 2.0 <= p_lo < p_hi:
        raise ValueError(f"pitch_range_px must satisfy 2 <= min < max, got {pitch_range_px!r}")
    dark_fraction = _check_fraction("dark_fraction", dark_fraction)
    dead_fraction = _check_fraction("dead_fraction", dead_fraction)
    if isinstance(max_distortion_degree, bool) or not isinstance(max_distortion_degree, (int, np.integer)) \
            or not 1 <= max_distortion_degree <= 5:
        raise ValueError(f"max_distortion_degree must be an integer from 1 to 5, got {max_distortion_degree!r}")
    index_scale = 1.0
    h, w = img.shape
    if min(h, w) < 3 * p_lo:
        raise ValueError(f"white of shape {white.shape} is smaller than three pitches of pitch_range_px {p_lo}")

    kmat, phases = _spectral_lattice(img, (p_lo, p_hi))
    basis = np.linalg.inv(kmat)
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    # Bright centres where every k.(x - o) is an integer: the phases give o up to a lattice vector.
    offset = basis @ (-phases / (2.0 * np.pi))
    basis = _reduce_basis(basis)
    offset = offset + basis @ np.rint(np.linalg.solve(basis, centre - offset))
    pitch = float(np.mean(np.linalg.norm(basis, axis=0)))
    if not p_lo <= pitch <= p_hi:
        raise ValueError(f"lattice pitch {pitch:.2f} px found outside pitch_range_px {pitch_range_px!r}")
    margin = 0.5 * pitch if margin_px is None else _positive("margin_px", margin_px)

    # The spectral guess is exact only near the crop: an affine fit there first, then the whole image with the
    # distortion terms (the lattice re-origined on the lenslet nearest the centre in between).
    distortion = np.zeros((0, 2))
    for radius, degree, pad in ((0.4 * min(h, w, 1024), 1, 0.0), (np.inf, max_distortion_degree, 0.25 * pitch)):
        idx = _sites(offset, basis, (h, w), margin - pad)
        pred = offset + idx @ basis.T
        near = np.hypot(*(pred - centre).T) <= radius
        idx, pred = idx[near], pred[near]
        cent = _Centroider(img, pitch, pred)
        brightness = cent.brightness()
        lit = (brightness > dark_fraction * np.percentile(brightness, 95)) \
            & (brightness > dead_fraction * _local_median(brightness, idx))
        # A window cut by the border has a false brightness and loses the neighbours on one side, which pulls it
        # inwards: such lenslets are measured, but neither fitted nor used for the illumination gradient.
        whole = (pred.min(axis=1) >= cent.r) & (pred[:, 0] <= w - 1 - cent.r) & (pred[:, 1] <= h - 1 - cent.r)
        measured = cent.measure(_relative_gradient(brightness, idx, lit & whole, basis))
        # A window that slid onto a neighbour has left its own cell: not a measurement of this lenslet.
        cell = np.linalg.solve(basis, (measured - pred).T).T
        lit &= np.abs(cell).max(axis=1) < 0.35
        use = lit & whole
        if use.sum() < 6 + 2 * _n_terms(degree):
            raise ValueError(f"white: only {int(use.sum())} lit lenslets found, too few for a grid fit")
        offset, basis, distortion, inl = _select_lattice(idx[use], measured[use], degree, index_scale)
        if degree == 1:
            shift = np.rint(np.linalg.solve(basis, centre - offset)).astype(np.int64)
            offset = offset + basis @ shift
            index_scale = float(max(1, np.abs(_sites(offset, basis, (h, w), 0.0)).max()))

    found = _packing_of(basis)
    if found is None:
        ang = np.degrees(np.arccos(np.clip(basis[:, 0] @ basis[:, 1] / np.prod(np.linalg.norm(basis, axis=0)),
                                           -1, 1)))
        raise ValueError(f"white: lattice angle {ang:.1f} deg is neither rectangular (90) nor hexagonal (60/120)")
    if packing != "auto" and packing != found:
        raise ValueError(f"packing {packing!r} was asked for, but the white image shows a {found} lattice")
    centers = lattice_positions(idx, offset, basis, distortion, index_scale)
    res = (measured - centers)[use][inl]
    keep = (centers.min(axis=1) >= margin) & (centers[:, 0] <= w - 1 - margin) & (centers[:, 1] <= h - 1 - margin)
    measured = np.where(lit[:, None], measured, np.nan)
    a1 = basis[:, 0]
    return LensletGrid(
        centers_px=centers[keep], indices=idx[keep], basis_px=basis, offset_px=offset,
        pitch_px=float(np.mean(np.linalg.norm(basis, axis=0))), rotation_rad=float(np.arctan2(a1[1], a1[0])),
        packing=found, image_shape=(h, w), lit=lit[keep], measured_px=measured[keep],
        residual_rms_px=float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))), n_fit=int(inl.sum()),
        distortion_px=distortion, index_scale=index_scale,
        options=dict(packing=packing, pitch_range_px=[p_lo, p_hi], margin_px=margin, dark_fraction=dark_fraction,
                     dead_fraction=dead_fraction, max_distortion_degree=max_distortion_degree,
                     dark_subtracted=dark is not None),
    )

