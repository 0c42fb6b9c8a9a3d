"""The multi-frame resolution-enhancement network of seed 000 (section III), in torch.

Layout (seed 000, Fig. 3 and section III-A/C): the base frame, bilinearly up-sampled to the output size, goes
through the single-frame branch (a 3x3 convolution and two residual blocks); a registration network sees base and
auxiliary frame down-sampled to 64x64 (convolutions, ReLU, max-pooling, fully connected layers, tanh) and predicts
the translation (theta_x, theta_y) of each auxiliary frame (eq. 1); the auxiliary frames are translated by it,
up-sampled and passed through the auxiliary branch (same structure, weights shared between auxiliary frames); the
two feature stacks are merged and post-processed by two residual blocks into the output. 3x3 kernels everywhere,
LeakyReLU except in the registration network. Trained at x2.

Beyond the trained scale the seed applies the network through its bilinear front at the target scale. Measured
here (docs/superres.md) that loses to bicubic at x4: the residual blocks learned x2 detail, and at x4 the same
kernels see half the structure. So the default for larger scales runs the network at x2 and resamples its output
bicubically (``front="cascade"``); ``front="bilinear"`` is the seed's way, kept to measure it. And the
registration network, trained on 32-px patches, erred by 1-2 px on whole frames many times larger, so larger
frames are registered patch by patch at the training size (:meth:`MultiFrameSR.translations`).

Choices the seed leaves open, made here: the auxiliary features are averaged over the auxiliary frames (so the
network takes any number of frames >= 2; seed 000 uses 4); the output adds the up-sampled base frame (a global
residual); theta is in the normalised coordinates of ``torch.nn.functional.affine_grid`` (tanh's [-1, 1] spans
the frame).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_burst, check_scale, resolve_device

WEIGHTS_PATH = Path(__file__).with_name("weights") / "mfsr_x2.pt"
REG_SIZE_PX = 64
# About this many patches per frame pair go through the registration network (evenly spread); the median of their
# translations is the frame's.
MAX_REG_PATCHES = 64


class ResBlock(nn.Module):
    """conv 3x3 - LeakyReLU - conv 3x3, plus the input."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                                  nn.Conv2d(channels, channels, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


def _branch(in_channels: int, channels: int, n_blocks: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, channels, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                         *[ResBlock(channels) for _ in range(n_blocks)])


class RegistrationNet(nn.Module):
    """(base, auxiliary) at 64x64 -> translation (theta_x, theta_y) of the auxiliary frame, through tanh."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(2, 16, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * 8 * 8, 128), nn.ReLU(inplace=True), nn.Linear(128, 2),
                                  nn.Tanh())
        # Start from the identity: no translation until the data say otherwise.
        nn.init.zeros_(self.head[-2].weight)
        nn.init.zeros_(self.head[-2].bias)

    def forward(self, base: torch.Tensor, aux: torch.Tensor) -> torch.Tensor:
        pair = torch.cat([base, aux], dim=1)
        pair = F.interpolate(pair, size=(REG_SIZE_PX, REG_SIZE_PX), mode="bilinear", align_corners=False,
                             antialias=True)
        return self.head(self.features(pair))


class MultiFrameSR(nn.Module):
    """Seed 000's multi-frame resolution-enhancement model.

    Parameters
    ----------
    channels : int
        Feature channels of the branches and the post-processing.
    n_blocks : int
        Residual blocks per branch and in the post-processing (seed 000: 2).
    trained_scale : int
        The scale the weights were trained at (recorded in the checkpoint).
    reg_patch_px : int, optional
        Side of the training patches (recorded in the checkpoint): frames larger than that are registered patch
        by patch at this size, see :meth:`translations`. None: whole frames, as in training.
    """

    def __init__(self, channels: int = 24, n_blocks: int = 2, trained_scale: int = 2,
                 reg_patch_px: int | None = None) -> None:
        super().__init__()
        self.channels, self.n_blocks, self.trained_scale = channels, n_blocks, trained_scale
        self.reg_patch_px = reg_patch_px
        self.registration = RegistrationNet()
        self.single = _branch(1, channels, n_blocks)
        self.auxiliary = _branch(1, channels, n_blocks)
        self.post = nn.Sequential(_branch(2 * channels, channels, n_blocks), nn.Conv2d(channels, 1, 3, padding=1))

    def translations(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, K-1, 2) theta of every auxiliary frame of ``frames`` (B, K, h, w).

        The registration network sees its input resized to 64x64, so it learns the pixel scale of the training
        patches: on whole frames 3-8x larger its error grew to 0.5-2 px and the output fell below bicubic
        (docs/superres.md). With ``reg_patch_px`` set, a larger frame is cut into half-overlapping patches of that
        side (about ``MAX_REG_PATCHES`` of them, evenly spread), each registered as in training, and the median
        translation in pixels is the frame's.
        """
        b, k, h, w = frames.shape
        ph, pw = (h, w) if self.reg_patch_px is None else (min(h, self.reg_patch_px), min(w, self.reg_patch_px))
        sh, sw = max(ph // 2, 1), max(pw // 2, 1)  # half-overlapping: small frames still give several patches
        # Every step-th patch each way keeps about MAX_REG_PATCHES of them.
        step = max(1, math.ceil(math.sqrt(((h - ph) // sh + 1) * ((w - pw) // sw + 1) / MAX_REG_PATCHES)))
        patches = frames.unfold(2, ph, sh).unfold(3, pw, sw)[:, :, ::step, ::step]
        patches = patches.permute(0, 2, 3, 1, 4, 5).reshape(-1, k, ph, pw)
        n = patches.shape[0] // b
        base = patches[:, :1].expand(-1, k - 1, -1, -1).reshape(-1, 1, ph, pw)
        aux = patches[:, 1:].reshape(-1, 1, ph, pw)
        theta = self.registration(base, aux).reshape(b, n, k - 1, 2)
        if n == 1:
            return theta[:, 0]
        # theta is relative to the patch: in pixels theta * side / 2; back to the frame's normalised coordinates.
        px = theta * torch.tensor([pw / 2, ph / 2], dtype=theta.dtype, device=theta.device)
        return px.median(dim=1).values * torch.tensor([2 / w, 2 / h], dtype=theta.dtype, device=theta.device)

    def forward(self, frames: torch.Tensor, scale: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Super-resolve (B, K, h, w) bursts to (B, 1, h*scale, w*scale); also returns theta (B, K-1, 2)."""
        b, k, h, w = frames.shape
        size = (h * scale, w * scale)
        theta = self.translations(frames)
        # affine_grid samples the input at A @ p: sampling at p + theta moves the auxiliary content by -theta.
        eye = torch.eye(2, dtype=frames.dtype, device=frames.device).expand(b * (k - 1), 2, 2)
        grid = F.affine_grid(torch.cat([eye, theta.reshape(-1, 2, 1)], dim=2), (b * (k - 1), 1, h, w),
                             align_corners=False)
        aligned = F.grid_sample(frames[:, 1:].reshape(b * (k - 1), 1, h, w), grid, mode="bilinear",
                                padding_mode="border", align_corners=False)
        up_base = F.interpolate(frames[:, :1], size=size, mode="bilinear", align_corners=False)
        up_aux = F.interpolate(aligned, size=size, mode="bilinear", align_corners=False)
        single = self.single(up_base)
        multi = self.auxiliary(up_aux).reshape(b, k - 1, self.channels, *size).mean(dim=1)
        return up_base + self.post(torch.cat([single, multi], dim=1)), theta


def theta_from_shifts(shifts_px: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """Normalised theta that aligns frames displaced by ``shifts_px`` (..., 2) (dx, dy) on frames of ``shape``."""
    h, w = shape
    return torch.stack([shifts_px[..., 0] * 2.0 / w, shifts_px[..., 1] * 2.0 / h], dim=-1)


def load_model(path: str | Path = WEIGHTS_PATH, device: str | torch.device = "cpu") -> MultiFrameSR:
    """The trained model in eval mode; ``path`` is a checkpoint written by ``bench/train_superres.py``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no network weights at {path}; train them with bench/train_superres.py")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    patch = ckpt.get("meta", {}).get("patch_lr")
    model = MultiFrameSR(channels=int(ckpt["channels"]), n_blocks=int(ckpt["n_blocks"]),
                         trained_scale=int(ckpt["scale"]), reg_patch_px=None if patch is None else int(patch))
    model.load_state_dict(ckpt["state_dict"])
    return model.to(device).eval()


_CACHE: dict[tuple[str, str], MultiFrameSR] = {}


FRONTS = ("cascade", "bilinear")


def network_super_resolve(frames, scale: int, *, weights: str | Path = WEIGHTS_PATH, front: str = "cascade",
                          device: str | torch.device | None = None) -> np.ndarray:
    """Super-resolve a burst with seed 000's network.

    Parameters
    ----------
    frames : (K, H, W) array_like or sequence of 2-D arrays
        The burst, K >= 2; frame 0 is the base frame whose geometry the output keeps.
    scale : int
        Output pixels per input pixel (the network is trained at 2).
    weights : str or Path
        Checkpoint; default the committed ``weights/mfsr_x2.pt``.
    front : {"cascade", "bilinear"}
        For scales above the trained one: ``"cascade"`` runs the network at the trained scale and resamples its
        output bicubically to ``scale``; ``"bilinear"`` feeds the bilinear front at ``scale`` directly (seed 000).
    device : str or torch.device, optional
        Default CUDA when available, else CPU.

    Returns
    -------
    ndarray
        (H * scale, W * scale) float32 image in the input's intensity scale.

    References
    ----------
    Seed 000, "Multi-frame resolution-enhanced autostereoscopic system for on-machine 3D surface metrology",
    section III, Fig. 3, eq. (1)-(2).
    """
    stack = check_burst(frames)
    scale = check_scale(scale)
    if front not in FRONTS:
        raise ValueError(f"front must be one of {FRONTS}, got {front!r}")
    dev = resolve_device(device)
    key = (str(Path(weights).resolve()), str(dev))
    if key not in _CACHE:
        # Channels-last lets oneDNN run the 16-channel convolutions of the output grid about twice as fast on CPU,
        # with the same result to 1e-5 (docs/superres.md, speed).
        _CACHE[key] = load_model(weights, dev).to(memory_format=torch.channels_last)
    model = _CACHE[key]
    lo, hi = np.percentile(stack[0], [0.5, 99.5])
    span = float(hi - lo) if hi > lo else 1.0
    x = torch.from_numpy((stack - np.float32(lo)) / np.float32(span)).to(dev)[None]
    net_scale = model.trained_scale if front == "cascade" and scale > model.trained_scale else scale
    with torch.inference_mode():
        out, _ = model(x, net_scale)
    image = out[0, 0].float().cpu().numpy() * span + lo
    if net_scale != scale:
        h, w = stack.shape[1:]
        image = cv2.resize(image, (w * scale, h * scale), interpolation=cv2.INTER_CUBIC)
    return image.astype(np.float32)
