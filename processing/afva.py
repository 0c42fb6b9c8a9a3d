"""Adaptive focus volume aggregation (AFVA): a small CNN that aggregates the focus volume, trained once as a prior.

Seed 001 (Gao & Cheung, Sensors 2023) replaces the box aggregation of the focus volume by a network trained, for
each measured sample, without ground truth. On this project's CPUs that per-sample training cannot converge in the
time a measurement can afford (docs/afva.md: 25 min for 32 x 256 x 256, and repeated runs disagree by 1.3 µm), so
the network here is a *prior*: trained once, with ground truth, on simulated Z-sweeps over many real photographs
(bench/train_afva.py; the weights ship in ``afva_prior.pt`` next to this module, with the command, seed, time and
torch version that made them). A measurement runs it forward; optionally it is adapted to the sample for a few
epochs with the seed's unsupervised loss.

Input (:func:`focus_features`): the logarithm of the Tenengrad focus measure averaged over 5 x 5 px (the box
pipeline's own volume) and over 15 x 15 px (more context for weak texture), each shifted so that its maximum over
depth is 0 (so the input does not depend on the texture's contrast).

Network (:class:`AfvaNet`, ``C`` = 8 channels): a 3x3x3 convolution 2 -> C, four residual blocks of separable
convolutions (a 1x3x3 spatial convolution with dilation 1, 2, 4 and 8, then a 3x1x1 one along depth), a 1x1x1
convolution C -> 1 that starts at zero and is added to the 5 x 5 input: the untrained network is exactly box
aggregation, and the prior learns corrections on top of it. Output: logits over depth, whose softmax is the
aggregated focus volume; :mod:`processing.sff` takes its winner-take-all slice, interpolates it with the same
three-point Gaussian and refines it as for box aggregation.

Prior training (bench/train_afva.py) minimises the cross-entropy between the softmax over depth and a Gaussian of
one slice around the true depth (whose three-point Gaussian fit is the true depth), plus the L1 error of that fit
at the winning slice, on textured pixels.

Adaptation (``epochs`` > 0; seed 001 Sect. 2.2, eq. 2-4): Adam steps on random lateral crops with the loss

    L = mean |alpha eps + X^r - X0~| + beta (mean |d/dx X^r| + mean |d/dy X^r|)

where ``X^r`` is the expected slice index under the Gumbel-softmax over depth, ``X0~`` the box winner-take-all
resampled at a random sub-pixel shift, ``eps ~ N(0, 1)``; alpha = 0.25, beta = 1.0, depths in slice units.

Memory is bounded by tiling: inference runs on lateral tiles of ``tile_px`` with a halo of :data:`HALO_PX`, wider
than the receptive field, so tiled and whole-volume inference agree to float rounding.

References
----------
.. [1] S. Gao, C. F. Cheung, "Autostereoscopic 3D measurement based on adaptive focus volume aggregation",
       Sensors 23 (2023) 9419, Sect. 2.1-2.2 (network, eq. 1-4) and Sect. 3 (settings).
.. [2] E. Jang, S. Gu, B. Poole, "Categorical reparameterization with Gumbel-softmax", ICLR 2017.
.. [3] F. Yu, V. Koltun, "Multi-scale context aggregation by dilated convolutions", ICLR 2016.
.. [4] S. Pertuz, D. Puig, M. A. Garcia, "Analysis of focus measure operators for shape-from-focus",
       Pattern Recognition 46 (2013) 1415-1432 (Tenengrad).
"""

from __future__ import annotations

import pickle
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from processing._box import box_mean
from processing.focus import check_image, intensity_scale, sobel_energy

PRIOR_PATH = Path(__file__).with_name("afva_prior.pt")
"""The trained prior's weights and the record of how they were made (bench/train_afva.py)."""
FOCUS_WINDOWS = (5, 15)
"""Windows (px) of the Tenengrad means that are the network's input channels; the first is the box pipeline's."""
DILATIONS = (1, 2, 4, 8)
# Lateral receptive-field radius: 1 (first 3x3x3 layer) + 1 + 2 + 4 + 8 (dilated blocks) = 16 px on the features;
# the tile halo is that (the features themselves are computed on the whole frame, so they need none).
HALO_PX = 16
# Focus values are floored at this fraction of the stack's mean before the logarithm: a flat, noiseless pixel
# would otherwise give log(0); it is far below the focus of 8-bit sensor noise (~1e-2 of a textured mean).
_FLOOR = np.float32(1e-4)


class AfvaNet(nn.Module):
    """The aggregation network (see the module docstring for the layers).

    ``forward(features)`` takes a (F, K, H, W) tensor of :func:`focus_features` and returns (K, H, W) logits over
    depth: the first feature plus a learned correction, which is zero before training.
    """

    def __init__(self, channels: int = 8, n_features: int = len(FOCUS_WINDOWS)) -> None:
        super().__init__()
        c = channels
        self.head = nn.Conv3d(n_features, c, 3, padding=1)
        self.lateral = nn.ModuleList([nn.Conv3d(c, c, (1, 3, 3), padding=(0, d, d), dilation=(1, d, d))
                                      for d in DILATIONS])
        self.depth = nn.ModuleList([nn.Conv3d(c, c, (3, 1, 1), padding=(1, 0, 0)) for _ in DILATIONS])
        self.tail = nn.Conv3d(c, 1, 1)
        nn.init.zeros_(self.tail.weight)
        nn.init.zeros_(self.tail.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        x = features[None]
        h = F.relu(self.head(x))
        for lateral, depth in zip(self.lateral, self.depth):
            h = h + F.relu(depth(F.relu(lateral(h))))
        return (x[:, 0] + self.tail(h)[:, 0])[0]


@dataclass
class AfvaResult:
    """Result of :func:`aggregate_focus_volume`.

    Attributes
    ----------
    volume
        (K, H, W) float32 aggregated focus volume: the softmax over depth of the network's output; its
        winner-take-all slice is the AFVA depth.
    losses
        Adaptation loss of every epoch (empty without adaptation).
    train_s, infer_s
        Wall time of adaptation and of inference (features included), s.
    device
        Where it ran (``'cpu'``, ``'cuda:0'``, ...).
    crop_px, tiles
        Lateral (rows, cols) of the adaptation crop and the number of inference tiles.
    options
        The options used and the prior's record (``prior``: how its weights were made).
    """

    volume: np.ndarray
    losses: list[float]
    train_s: float
    infer_s: float
    device: str
    crop_px: tuple[int, int]
    tiles: int
    options: dict = field(default_factory=dict)


def resolve_device(device: str) -> torch.device:
    """``'auto'`` (CUDA when present, else CPU), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``; ValueError otherwise."""
    if not isinstance(device, str):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {device!r}")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} was asked for but CUDA is not available")
    return dev


def _int_at_least(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def focus_features(stack: np.ndarray) -> np.ndarray:
    """The network's input: log Tenengrad means over :data:`FOCUS_WINDOWS`, each with its maximum over depth at 0.

    Parameters
    ----------
    stack : (K, H, W) ndarray of uint8, uint16, float32 or float64
        Z-sweep slices or refocused planes, in depth order.

    Returns
    -------
    (len(FOCUS_WINDOWS), K, H, W) float32 ndarray

    Raises
    ------
    ValueError
        For a stack that is not a finite 3-D array of a supported dtype (the message names ``stack``).
    """
    check_image(stack, "stack", 3)
    scale = np.float32(intensity_scale(stack.dtype))
    energy = np.stack([sobel_energy(im.astype(np.float32) * scale) for im in stack])
    out = np.empty((len(FOCUS_WINDOWS), *stack.shape), np.float32)
    for i, window in enumerate(FOCUS_WINDOWS):
        focus = np.stack([box_mean(e, window) for e in energy])
        focus /= max(float(focus.mean()), 1e-30)
        np.log(focus + _FLOOR, out=out[i])
        out[i] -= out[i].max(axis=0, keepdims=True)
    return out


def load_prior(path: str | Path = PRIOR_PATH) -> tuple[AfvaNet, dict]:
    """The trained prior: an :class:`AfvaNet` in eval mode and its record (command, seed, time, torch version,
    training textures, loss). ``ValueError`` naming ``path`` if it holds no AFVA prior."""
    try:
        saved = torch.load(Path(path), map_location="cpu", weights_only=True)
        net = AfvaNet(int(saved["record"]["channels"]))
        net.load_state_dict(saved["state_dict"])
    except (OSError, EOFError, KeyError, RuntimeError, TypeError, pickle.UnpicklingError) as exc:
        raise ValueError(f"path {str(path)!r} holds no AFVA prior: {exc}") from None
    return net.eval(), dict(saved["record"])


@contextmanager
def _deterministic():
    """Deterministic kernels for the duration of one aggregation; the process-wide settings are restored."""
    algorithms = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    cudnn = (torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(algorithms, warn_only=warn_only)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = cudnn


def soft_depth(logits: torch.Tensor, gumbel: torch.Tensor | None = None) -> torch.Tensor:
    """Expected slice index under the (Gumbel-)softmax over depth (dim 0), temperature 1."""
    p = torch.softmax(logits if gumbel is None else logits + gumbel, dim=0)
    k = torch.arange(logits.shape[0], dtype=logits.dtype, device=logits.device)
    return torch.einsum("k,k...->...", k, p)


def gaussian_fit_depth(logits: torch.Tensor) -> torch.Tensor:
    """Winner-take-all slice plus the three-point Gaussian offset of the softmax at it, in slice units, as
    :mod:`processing.sff` interpolates (a Gaussian on the softmax is a parabola on the logits); differentiable
    in the logits, the winner taken as given. Winners at the first or last slice keep their index."""
    k_slices = logits.shape[0]
    win = logits.detach().argmax(dim=0, keepdim=True).clamp(1, k_slices - 2)
    lo, mid, hi = (logits.gather(0, win + d)[0] for d in (-1, 0, 1))
    curvature = (lo - 2 * mid + hi).clamp(max=-1e-6)
    offset = ((lo - hi) / (2 * curvature)).clamp(-1.0, 1.0)
    return win[0].to(logits.dtype) + offset


def prior_loss(logits: torch.Tensor, truth_index: torch.Tensor, mask: torch.Tensor,
               sigma_slices: float = 1.0, fit_weight: float = 0.5) -> torch.Tensor:
    """The prior's training loss on one volume (bench/train_afva.py): cross-entropy of the softmax over depth
    against a Gaussian of ``sigma_slices`` around ``truth_index`` (H, W) plus ``fit_weight`` times the L1 error of
    :func:`gaussian_fit_depth`, both averaged over ``mask`` (H, W bool: the pixels whose depth texture shows)."""
    k = torch.arange(logits.shape[0], dtype=logits.dtype, device=logits.device)[:, None, None]
    target = torch.softmax(-0.5 * ((k - truth_index) / sigma_slices) ** 2, dim=0)
    cross_entropy = -(target * torch.log_softmax(logits, dim=0)).sum(dim=0)
    fit = (gaussian_fit_depth(logits) - truth_index).abs()
    weight = mask.to(logits.dtype)
    return ((cross_entropy + fit_weight * fit) * weight).sum() / weight.sum().clamp(min=1.0)


def _resampled(x0: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``x0`` bilinearly interpolated at the pixel grid moved by ``shift`` (dx, dy) pixels, borders clamped."""
    h, w = x0.shape
    ys = torch.arange(h, dtype=x0.dtype, device=x0.device) + shift[1]
    xs = torch.arange(w, dtype=x0.dtype, device=x0.device) + shift[0]
    gy, gx = torch.meshgrid(2 * ys / max(h - 1, 1) - 1, 2 * xs / max(w - 1, 1) - 1, indexing="ij")
    grid = torch.stack([gx, gy], dim=-1)[None]
    return F.grid_sample(x0[None, None], grid, mode="bilinear", padding_mode="border", align_corners=True)[0, 0]


def _tiles(n: int, core: int) -> list[tuple[int, int]]:
    return [(a, min(a + core, n)) for a in range(0, n, core)]


def aggregate_focus_volume(stack: np.ndarray, initial_index: np.ndarray, *, epochs: int = 0,
                           alpha: float = 0.25, beta: float = 1.0, learning_rate: float = 1e-4, seed: int = 0,
                           device: str = "auto", train_crop_px: int = 128, tile_px: int = 256,
                           prior: str | Path = PRIOR_PATH,
                           progress: Callable[[float, float], None] | None = None) -> AfvaResult:
    """Aggregate a focus stack's focus volume with the AFVA prior, adapted to the stack for ``epochs`` steps.

    Parameters
    ----------
    stack : (K, H, W) ndarray of uint8, uint16, float32 or float64
        Z-sweep slices or refocused light-field planes, in depth order.
    initial_index : (H, W) array_like of int or float
        The coarse depth ``X0`` in slice-index units, 0..K-1 (the box winner-take-all slice), the target of the
        adaptation loss.
    epochs : int, default 0
        Adaptation epochs, each one Adam step on one random crop; 0 runs the prior as it is (deterministic).
    alpha, beta : float, default 0.25, 1.0
        Noise scale of the identical-distribution loss and weight of the smoothness loss ([1]_ eq. 2-4).
    learning_rate : float, default 1e-4
        Adam step size of the adaptation.
    seed : int, default 0
        Seeds the adaptation's crops, Gumbel and loss noise and resampling of ``X0`` (no effect with
        ``epochs=0``): the same seed and input give the same volume on the same device.
    device : str, default 'auto'
        ``'auto'`` (CUDA when present, else CPU), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``.
    train_crop_px : int, default 128
        Side of the random lateral crop of each adaptation step (all slices); a smaller volume is used whole.
    tile_px : int, default 256
        Side of the lateral inference tiles (plus a halo of :data:`HALO_PX` on each side), which bounds memory.
    prior : path, default :data:`PRIOR_PATH`
        The weights to start from (:func:`load_prior`).
    progress : callable, optional
        Called as ``progress(fraction, eta_s)`` after every epoch and at the end: the fraction of the work done
        and an estimate of the seconds left (remaining epochs at the mean epoch time so far, plus inference
        estimated from the forward share of a training step).

    Returns
    -------
    AfvaResult
        ``volume`` (K, H, W) float32 softmax over depth, adaptation losses, timings, device, crop and tile count.

    Raises
    ------
    ValueError
        For a stack that is not a finite (K, H, W) array of a supported dtype or has fewer than 3 slices, an
        ``initial_index`` of another shape or outside 0..K-1 or not finite, a negative ``epochs``, a
        ``train_crop_px`` or ``tile_px`` under 8, a negative ``alpha``/``beta``, a non-positive
        ``learning_rate``, an unknown or unavailable device, or a ``prior`` that holds no prior. The message
        names the argument.

    References
    ----------
    .. [1] S. Gao, C. F. Cheung, Sensors 23 (2023) 9419, Sect. 2.2, eq. 1-4; Sect. 3 (alpha, beta).
    """
    check_image(stack, "stack", 3)
    k_slices, h, w = stack.shape
    if k_slices < 3:
        raise ValueError(f"stack must have at least 3 slices, got {k_slices}")
    x0 = np.asarray(initial_index)
    if x0.dtype.kind not in "fiu":
        raise ValueError(f"initial_index must be numeric, got dtype {x0.dtype}")
    if x0.shape != (h, w):
        raise ValueError(f"initial_index has shape {x0.shape}, the stack's slices are {(h, w)}")
    x0 = x0.astype(np.float32)
    if not np.isfinite(x0).all() or x0.min() < 0 or x0.max() > k_slices - 1:
        raise ValueError(f"initial_index must be finite slice indices in 0..{k_slices - 1}")
    epochs = _int_at_least("epochs", epochs, 0)
    train_crop_px = _int_at_least("train_crop_px", train_crop_px, 8)
    tile_px = _int_at_least("tile_px", tile_px, 8)
    for name, value in (("alpha", alpha), ("beta", beta)):
        if not float(value) >= 0:
            raise ValueError(f"{name} must be >= 0, got {value!r}")
    if not float(learning_rate) > 0:
        raise ValueError(f"learning_rate must be positive, got {learning_rate!r}")
    dev = resolve_device(device)
    net, record = load_prior(prior)
    options = dict(epochs=epochs, alpha=float(alpha), beta=float(beta), learning_rate=float(learning_rate),
                   seed=int(seed), train_crop_px=train_crop_px, tile_px=tile_px, prior=record)

    started = time.perf_counter()
    features_np = focus_features(stack)
    features_s = time.perf_counter() - started
    with _deterministic():
        gen = torch.Generator().manual_seed(int(seed))
        net.to(dev)
        features = torch.from_numpy(features_np).to(dev)
        x0_t = torch.from_numpy(x0).to(dev)
        crop = (min(train_crop_px, h), min(train_crop_px, w))
        tiles = [(r, c) for r in _tiles(h, tile_px) for c in _tiles(w, tile_px)]
        infer_px = sum((min(r[1] + HALO_PX, h) - max(r[0] - HALO_PX, 0)) *
                       (min(c[1] + HALO_PX, w) - max(c[0] - HALO_PX, 0)) for r, c in tiles)
        # A training step is about one forward and two backward passes' worth of work.
        infer_share = infer_px / (3.0 * crop[0] * crop[1])
        total_work = epochs + infer_share

        losses: list[float] = []
        started = time.perf_counter()
        if epochs:
            optimiser = torch.optim.Adam(net.parameters(), lr=float(learning_rate))
            net.train()
        for epoch in range(epochs):
            r0 = int(torch.randint(0, h - crop[0] + 1, (1,), generator=gen))
            c0 = int(torch.randint(0, w - crop[1] + 1, (1,), generator=gen))
            u = torch.rand((k_slices, *crop), generator=gen).clamp_(1e-10, 1 - 1e-7)
            eps = torch.randn(crop, generator=gen)
            shift = torch.rand(2, generator=gen) - 0.5
            window = (slice(r0, r0 + crop[0]), slice(c0, c0 + crop[1]))
            depth = soft_depth(net(features[:, :, window[0], window[1]]), -torch.log(-torch.log(u)).to(dev))
            target = _resampled(x0_t[window], shift.to(dev))
            loss_id = (alpha * eps.to(dev) + depth - target).abs().mean()
            loss_smooth = (depth[:, 1:] - depth[:, :-1]).abs().mean() + (depth[1:] - depth[:-1]).abs().mean()
            loss = loss_id + beta * loss_smooth
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
            if progress is not None:
                per_epoch = (time.perf_counter() - started) / (epoch + 1)
                progress((epoch + 1) / total_work, per_epoch * (epochs - epoch - 1 + infer_share))
        train_s = time.perf_counter() - started

        started = time.perf_counter()
        net.eval()
        volume = np.empty(stack.shape, np.float32)
        with torch.no_grad():
            for (r_a, r_b), (c_a, c_b) in tiles:
                ra, rb = max(r_a - HALO_PX, 0), min(r_b + HALO_PX, h)
                ca, cb = max(c_a - HALO_PX, 0), min(c_b + HALO_PX, w)
                logits = net(features[:, :, ra:rb, ca:cb])
                p = torch.softmax(logits, dim=0)[:, r_a - ra:r_b - ra, c_a - ca:c_b - ca]
                volume[:, r_a:r_b, c_a:c_b] = p.cpu().numpy()
        infer_s = time.perf_counter() - started + features_s
    if progress is not None:
        progress(1.0, 0.0)
    return AfvaResult(volume=volume, losses=losses, train_s=train_s, infer_s=infer_s, device=str(dev),
                      crop_px=crop, tiles=len(tiles), options=options)
