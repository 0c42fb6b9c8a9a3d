"""Adaptive focus volume aggregation (AFVA): a small CNN trained without ground truth for each measured sample.

Seed 001 (Gao & Cheung, Sensors 2023) replaces the box aggregation of the focus volume by a network that takes the
focus stack itself, measures focus with learnable filters guided by the Sobel measure, sweeps the focus volume with
1-D kernels along x and y and aggregates it with two parallel stacks of 3-D convolutions (one dilated). The network
is trained for the sample at hand only: its soft-argmax depth is pulled towards the coarse winner-take-all depth
``X0`` of box aggregation (identical-distribution loss) and made smooth (smoothness loss).

Layers (seed 001 Sect. 2.2, Sect. 3; ``C`` = ``channels``, 8 by default; ReLU after every layer but the last of a
block):

- learnable focus filters: a 3x3 convolution 1 -> C, five residual 3x3 group convolutions with eight groups
  (each feature map filtered on its own) and a 1x1 convolution C -> 1;
- Sobel guidance: the Tenengrad energy ``Gx^2 + Gy^2`` of the slice, through a 3x3 convolution 1 -> C, one
  residual 3x3 layer and a 1x1 convolution C -> 1, which brings it to the scale of the learnable measure; the two
  measures are added pixel by pixel;
- line sweeping: two layers of 1-D kernels of size 3 along x and, in parallel, along y (1 -> C -> C), fused by
  1x1 ("fully connected") layers 2C -> C -> 1;
- aggregation: two sub-networks of seven 3x3x3 convolutions over (depth, y, x), 1 -> C, five C -> C, C -> 1, one
  plain and one with dilation 3; their outputs are concatenated and fused by 1x1x1 convolutions 2 -> C -> 1 into
  the aggregated focus volume (logits over depth).

Training (per sample, Kaiming-normal initialisation, Adam): the depth of the network is the expectation of the slice
index under the Gumbel-softmax over depth (temperature 1), ``X^r = sum_k k p_k``; the loss is ([1]_ eq. 2-4)

    L = mean |alpha eps + X^r - X0~| + beta (mean |d/dx X^r| + mean |d/dy X^r|)

with ``eps ~ N(0, 1)`` drawn anew in every epoch, alpha = 0.25 and beta = 1.0, depths in slice-index units, and
``X0~`` the box winner-take-all index resampled at a random sub-pixel shift (bilinear) in every epoch, the seed's
"resampled via interpolation to simulate the coarse distribution". At inference the output is the softmax over
depth, whose winner-take-all slice is the depth; :mod:`processing.sff` then applies the same sub-step
interpolation, all-in-focus image and guided-filter refinement as for box aggregation.

Memory and time are bounded by cropping and tiling (the seed works on whole volumes): an epoch is one Adam step on
one random lateral crop of ``train_crop_px`` (all slices; the whole volume when it is smaller), and inference runs
on lateral tiles of ``tile_px`` with a halo of :data:`HALO_PX` pixels, wider than the network's receptive field, so
tiled and whole-volume inference agree to float rounding.

References
----------
.. [1] S. Gao, C. F. Cheung, "Autostereoscopic 3D measurement based on adaptive focus volume aggregation",
       Sensors 23 (2023) 9419, Sect. 2.1-2.2 (network, eq. 1-4) and Sect. 3 (settings).
.. [2] E. Jang, S. Gu, B. Poole, "Categorical reparameterization with Gumbel-softmax", ICLR 2017.
.. [3] K. He, X. Zhang, S. Ren, J. Sun, "Delving deep into rectifiers", ICCV 2015 (Kaiming initialisation).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from processing.focus import check_image, intensity_scale, sobel_energy

# Lateral receptive-field radius of the network: 6 (focus filters) + 2 (line sweeping) + 21 (dilated 3-D
# sub-network) = 29 px; the tile halo is a little wider.
HALO_PX = 32
_DILATION = 3


def _conv2d(c_in: int, c_out: int, kernel: tuple[int, int], groups: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel, padding=(kernel[0] // 2, kernel[1] // 2), groups=groups)


class _Residual(nn.Module):
    """``x + relu(conv(x))``."""

    def __init__(self, conv: nn.Module) -> None:
        super().__init__()
        self.conv = conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + F.relu(self.conv(x))


def _aggregation_branch(channels: int, dilation: int) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv3d(1, channels, 3, padding=dilation, dilation=dilation), nn.ReLU()]
    for _ in range(5):
        layers += [nn.Conv3d(channels, channels, 3, padding=dilation, dilation=dilation), nn.ReLU()]
    layers.append(nn.Conv3d(channels, 1, 3, padding=dilation, dilation=dilation))
    return nn.Sequential(*layers)


class AfvaNet(nn.Module):
    """The aggregation network of seed 001 (Fig. 3); see the module docstring for the layers.

    ``forward(images, sobel)`` takes two (K, H, W) tensors, the normalised slices and the logarithm of their
    normalised Sobel energy, and returns (K, H, W) logits over depth.

    With ``skip=True`` the Sobel block, the line sweeping and the aggregation are residual (each adds its output
    to its input) and the last layer of each of them starts at zero, so the untrained network's volume is the log
    Sobel measure and training learns the aggregation on top of it. ``skip=False`` is the seed's plain stack,
    whose Kaiming-initialised output carries no focus information at the start (see docs/afva.md for what 100
    epochs make of each).
    """

    def __init__(self, channels: int = 8, skip: bool = True) -> None:
        super().__init__()
        self.skip = bool(skip)
        c = channels
        self.focus = nn.Sequential(_conv2d(1, c, (3, 3)), nn.ReLU(),
                                   *[_Residual(_conv2d(c, c, (3, 3), groups=8)) for _ in range(5)],
                                   nn.Conv2d(c, 1, 1))
        self.sobel = nn.Sequential(_conv2d(1, c, (3, 3)), nn.ReLU(), _Residual(_conv2d(c, c, (3, 3))),
                                   nn.Conv2d(c, 1, 1))
        self.sweep_x = nn.Sequential(_conv2d(1, c, (1, 3)), nn.ReLU(), _conv2d(c, c, (1, 3)), nn.ReLU())
        self.sweep_y = nn.Sequential(_conv2d(1, c, (3, 1)), nn.ReLU(), _conv2d(c, c, (3, 1)), nn.ReLU())
        self.sweep_fuse = nn.Sequential(nn.Conv2d(2 * c, c, 1), nn.ReLU(), nn.Conv2d(c, 1, 1))
        self.plain = _aggregation_branch(c, 1)
        self.dilated = _aggregation_branch(c, _DILATION)
        self.fuse = nn.Sequential(nn.Conv3d(2, c, 1), nn.ReLU(), nn.Conv3d(c, 1, 1))

    def last_layers(self) -> list[nn.Module]:
        """The layers that close a residual path (zero at the start with ``skip``)."""
        return [self.focus[-1], self.sobel[-1], self.sweep_fuse[-1], self.fuse[-1]]

    def forward(self, images: torch.Tensor, sobel: torch.Tensor) -> torch.Tensor:
        # Slices are a batch for the 2-D stages, then one single-channel volume for the 3-D ones.
        s = sobel[:, None]
        measure = self.focus(images[:, None]) + self.sobel(s) + (s if self.skip else 0)
        swept = self.sweep_fuse(torch.cat([self.sweep_x(measure), self.sweep_y(measure)], dim=1))
        if self.skip:
            swept = swept + measure
        volume = swept[:, 0][None, None]
        out = self.fuse(torch.cat([self.plain(volume), self.dilated(volume)], dim=1))
        if self.skip:
            out = out + volume
        return out[0, 0]


@dataclass
class AfvaResult:
    """Result of :func:`aggregate_focus_volume`.

    Attributes
    ----------
    volume
        (K, H, W) float32 aggregated focus volume: the softmax over depth of the network's output; its
        winner-take-all slice is the AFVA depth.
    losses
        Training loss of every epoch.
    train_s, infer_s
        Wall time of training and of inference, s.
    device
        Where it ran (``'cpu'``, ``'cuda:0'``, ...).
    crop_px, tiles
        Lateral (rows, cols) of the training crop and the number of inference tiles.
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


def _positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _prepare(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slices standardised over the whole stack, and the log of their Sobel energy divided by its mean (global
    statistics, so that every training crop and inference tile sees the same scale). The log makes the softmax
    over depth of the Sobel measure its normalised focus curve."""
    images = stack.astype(np.float32) * np.float32(intensity_scale(stack.dtype))
    images -= images.mean()
    images /= max(float(images.std()), 1e-12)
    sobel = np.stack([sobel_energy(im) for im in images])
    sobel /= max(float(sobel.mean()), 1e-12)
    # Floor far below the mean energy: flat, noiseless pixels would otherwise give log(0).
    return images, np.log(sobel + np.float32(1e-4))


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


def _init_weights(net: AfvaNet, generator: torch.Generator) -> None:
    for module in net.modules():
        if isinstance(module, (nn.Conv2d, nn.Conv3d)):
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu", generator=generator)
            nn.init.zeros_(module.bias)
    if net.skip:
        for module in net.last_layers():
            nn.init.zeros_(module.weight)


def _soft_depth(logits: torch.Tensor, gumbel: torch.Tensor | None) -> torch.Tensor:
    """Expected slice index under the (Gumbel-)softmax over depth, temperature 1."""
    p = torch.softmax(logits if gumbel is None else logits + gumbel, dim=0)
    k = torch.arange(logits.shape[0], dtype=logits.dtype, device=logits.device)
    return torch.einsum("k,khw->hw", k, p)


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


def aggregate_focus_volume(stack: np.ndarray, initial_index: np.ndarray, *, epochs: int = 100,
                           channels: int = 8, alpha: float = 0.25, beta: float = 1.0, learning_rate: float = 1e-3,
                           seed: int = 0, device: str = "auto", train_crop_px: int = 128, tile_px: int = 256,
                           skip: bool = True, progress: Callable[[float, float], None] | None = None) -> AfvaResult:
    """Train the AFVA network on one focus stack and return its aggregated focus volume.

    Parameters
    ----------
    stack : (K, H, W) ndarray of uint8, uint16, float32 or float64
        Z-sweep slices or refocused light-field planes, in depth order.
    initial_index : (H, W) array_like of int or float
        The coarse depth ``X0`` in slice-index units, 0..K-1: the winner-take-all slice of box aggregation.
    epochs : int, default 100
        Training epochs, each one Adam step on one random crop (seed 001: 100).
    channels : int, default 8
        Feature channels of every layer (seed 001: 8); a multiple of the eight groups of the focus filters.
    alpha, beta : float, default 0.25, 1.0
        Noise scale of the identical-distribution loss and weight of the smoothness loss ([1]_ eq. 2-4).
    learning_rate : float, default 1e-3
        Adam step size.
    seed : int, default 0
        Seeds the initial weights, the Gumbel and loss noise, the crops and the resampling of ``X0``: the same
        seed and input give the same volume on the same device.
    device : str, default 'auto'
        ``'auto'`` (CUDA when present, else CPU), ``'cpu'``, ``'cuda'`` or ``'cuda:N'``.
    train_crop_px : int, default 128
        Side of the random lateral crop of each training step (all slices), which bounds training memory and
        time per epoch; a smaller volume is used whole.
    tile_px : int, default 256
        Side of the lateral inference tiles (plus a halo of :data:`HALO_PX` on each side), which bounds memory.
    skip : bool, default True
        Residual paths that carry the Sobel measure to the output (see :class:`AfvaNet`); False is the seed's
        plain network.
    progress : callable, optional
        Called as ``progress(fraction, eta_s)`` after every epoch and at the end: the fraction of the work done
        and an estimate of the seconds left (remaining epochs at the mean epoch time so far, plus inference
        estimated from the forward share of a training step).

    Returns
    -------
    AfvaResult
        ``volume`` (K, H, W) float32 softmax over depth, training losses, timings, device, crop and tile count.

    Raises
    ------
    ValueError
        For a stack that is not a finite (K, H, W) array of a supported dtype or has fewer than 3 slices, an
        ``initial_index`` of another shape or outside 0..K-1 or not finite, a non-positive ``epochs``,
        ``train_crop_px`` or ``tile_px``, ``channels`` not a multiple of 8, a negative ``alpha``/``beta``, a
        non-positive ``learning_rate``, or an unknown or unavailable device. The message names the argument.

    References
    ----------
    .. [1] S. Gao, C. F. Cheung, Sensors 23 (2023) 9419, Sect. 2.2, eq. 1-4; Sect. 3 (alpha, beta, channels,
           epochs, Kaiming initialisation).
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
    epochs = _positive_int("epochs", epochs)
    channels = _positive_int("channels", channels, 8)
    if channels % 8:
        raise ValueError(f"channels must be a multiple of the 8 groups of the focus filters, got {channels}")
    train_crop_px = _positive_int("train_crop_px", train_crop_px, 8)
    tile_px = _positive_int("tile_px", tile_px, 8)
    for name, value in (("alpha", alpha), ("beta", beta)):
        if not float(value) >= 0:
            raise ValueError(f"{name} must be >= 0, got {value!r}")
    if not float(learning_rate) > 0:
        raise ValueError(f"learning_rate must be positive, got {learning_rate!r}")
    dev = resolve_device(device)
    options = dict(epochs=epochs, channels=channels, alpha=float(alpha), beta=float(beta),
                   learning_rate=float(learning_rate), seed=int(seed), train_crop_px=train_crop_px, tile_px=tile_px,
                   skip=bool(skip))

    images_np, sobel_np = _prepare(stack)
    with _deterministic():
        gen = torch.Generator().manual_seed(int(seed))
        net = AfvaNet(channels, skip)
        _init_weights(net, gen)
        net.to(dev)
        images, sobel = torch.from_numpy(images_np).to(dev), torch.from_numpy(sobel_np).to(dev)
        x0_t = torch.from_numpy(x0).to(dev)
        crop = (min(train_crop_px, h), min(train_crop_px, w))
        optimiser = torch.optim.Adam(net.parameters(), lr=float(learning_rate))

        tiles = [(r, c) for r in _tiles(h, tile_px) for c in _tiles(w, tile_px)]
        infer_px = sum((min(r[1] + HALO_PX, h) - max(r[0] - HALO_PX, 0)) *
                       (min(c[1] + HALO_PX, w) - max(c[0] - HALO_PX, 0)) for r, c in tiles)
        # A training step is about one forward and two backward passes' worth of work.
        infer_share = infer_px / (3.0 * crop[0] * crop[1])
        total_work = epochs + infer_share

        losses: list[float] = []
        started = time.perf_counter()
        net.train()
        for epoch in range(epochs):
            r0 = int(torch.randint(0, h - crop[0] + 1, (1,), generator=gen))
            c0 = int(torch.randint(0, w - crop[1] + 1, (1,), generator=gen))
            u = torch.rand((k_slices, *crop), generator=gen).clamp_(1e-10, 1 - 1e-7)
            eps = torch.randn(crop, generator=gen)
            shift = torch.rand(2, generator=gen) - 0.5
            window = (slice(r0, r0 + crop[0]), slice(c0, c0 + crop[1]))
            logits = net(images[:, window[0], window[1]], sobel[:, window[0], window[1]])
            depth = _soft_depth(logits, -torch.log(-torch.log(u)).to(dev))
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
                logits = net(images[:, ra:rb, ca:cb], sobel[:, ra:rb, ca:cb])
                p = torch.softmax(logits, dim=0)[:, r_a - ra:r_b - ra, c_a - ca:c_b - ca]
                volume[:, r_a:r_b, c_a:c_b] = p.cpu().numpy()
        infer_s = time.perf_counter() - started
    if progress is not None:
        progress(1.0, 0.0)
    return AfvaResult(volume=volume, losses=losses, train_s=train_s, infer_s=infer_s, device=str(dev),
                      crop_px=crop, tiles=len(tiles), options=options)
