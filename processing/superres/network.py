"""A learned refinement of the classical burst fusion: a small CNN that predicts the residual of the MAP estimate.

Seed 000 (section III, Fig. 3) fuses a burst with a network that registers the frames itself and learns the fusion
and the image prior at once. Trained here on two CPU cores that network stayed 1.2 dB below the classical solver
(issue 16; docs/superres.md): its registration branch erred by ~0.15 px where :func:`register` errs by 0.003 px,
and 35 minutes of one core are far from the convergence the seed's GPU training reached. So the parts the classical
pipeline does well stay classical, and the network does what it does badly:

1. registration (:func:`processing.superres.register`) and fusion by the robust MAP solver
   (:func:`processing.superres.map_super_resolve`) at x2, with the instrument's PSF: the data term of all frames;
2. a CNN that adds a learned correction to that estimate: the part of the image its bilateral-TV prior gets
   wrong (staircase edges, left-over aliasing, noise), learned from real photographs through the simulator's
   degradation (``bench/train_superres.py``).

The CNN runs at the input sampling on the x2 estimate folded into 4 channels (pixel unshuffle, as FFDNet does for
denoising), with the PSF sigma as a fifth, constant channel; residual blocks; the 4 output channels unfolded back
(pixel shuffle, ESPCN) and added to the estimate. Above x2 the refined x2 image is resampled bicubically, as the
classical ``solve_scale=2`` path: four frames hold about 2x the samples per axis.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_burst, check_scale, resolve_device
from .classical import map_super_resolve
from .registration import register

WEIGHTS_PATH = Path(__file__).with_name("weights") / "map_refine_x2.pt"
# The scale the estimate is refined at (the pixel unshuffle folds 2 x 2 output pixels into one input pixel).
NET_SCALE = 2


class ResBlock(nn.Module):
    """conv 3x3 - LeakyReLU - conv 3x3, plus the input."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.LeakyReLU(0.1, inplace=True),
                                  nn.Conv2d(channels, channels, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class MapRefiner(nn.Module):
    """(B, 1, 2h, 2w) MAP estimate + PSF sigma -> refined estimate of the same size.

    Parameters
    ----------
    channels : int
        Feature channels.
    n_blocks : int
        Residual blocks.
    """

    def __init__(self, channels: int = 32, n_blocks: int = 3) -> None:
        super().__init__()
        self.channels, self.n_blocks = channels, n_blocks
        s2 = NET_SCALE * NET_SCALE
        self.head = nn.Sequential(nn.Conv2d(s2 + 1, channels, 3, padding=1), nn.LeakyReLU(0.1, inplace=True))
        self.blocks = nn.Sequential(*[ResBlock(channels) for _ in range(n_blocks)])
        self.tail = nn.Conv2d(channels, s2, 3, padding=1)
        # Start as the identity: the untrained refiner returns the MAP estimate.
        nn.init.zeros_(self.tail.weight)
        nn.init.zeros_(self.tail.bias)

    def forward(self, estimate: torch.Tensor, psf_sigma_px: torch.Tensor) -> torch.Tensor:
        """``estimate`` (B, 1, 2h, 2w) in [0, 1]-ish units, ``psf_sigma_px`` (B,) in input pixels."""
        folded = F.pixel_unshuffle(estimate, NET_SCALE)
        sigma = psf_sigma_px.to(folded.dtype)[:, None, None, None].expand(-1, 1, *folded.shape[-2:])
        features = self.head(torch.cat([folded, sigma], dim=1))
        return estimate + F.pixel_shuffle(self.tail(self.blocks(features)), NET_SCALE)


def load_model(path: str | Path = WEIGHTS_PATH, device: str | torch.device = "cpu") -> MapRefiner:
    """The trained refiner in eval mode; ``path`` is a checkpoint written by ``bench/train_superres.py``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no network weights at {path}; train them with bench/train_superres.py")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    model = MapRefiner(channels=int(ckpt["channels"]), n_blocks=int(ckpt["n_blocks"]))
    model.load_state_dict(ckpt["state_dict"])
    return model.to(device).eval()


_CACHE: dict[tuple[str, str], MapRefiner] = {}


def normalise(frames: np.ndarray) -> tuple[float, float]:
    """(offset, span) that map the burst's frame 0 to about [0, 1] (its 0.5 and 99.5 percentiles): the network's
    input units, in training as here."""
    lo, hi = np.percentile(frames[0], [0.5, 99.5])
    return float(lo), float(hi - lo) if hi > lo else 1.0


def refine(model: MapRefiner, estimate: torch.Tensor, psf_sigma_px: float) -> torch.Tensor:
    """``model`` applied to a (rows, cols) estimate in network units; rows and cols multiples of 2."""
    x = estimate[None, None]
    if x.device.type == "cpu":
        # Channels-last lets oneDNN run the convolutions about twice as fast on the CPU (same result to 1e-5).
        x = x.contiguous(memory_format=torch.channels_last)
    sigma = torch.full((1,), float(psf_sigma_px), device=x.device)
    return model(x, sigma)[0, 0]


def network_super_resolve(frames, scale: int, *, psf_sigma_px: float = 0.3, max_shift_px: float | None = None,
                          weights: str | Path = WEIGHTS_PATH, device: str | torch.device | None = None) -> np.ndarray:
    """Super-resolve a burst: registration, the MAP fusion at x2, and the trained CNN's correction of it.

    Parameters
    ----------
    frames : (K, H, W) array_like or sequence of 2-D arrays
        The burst, K >= 2; frame 0 is the reference whose geometry the output keeps.
    scale : int
        Output pixels per input pixel, 2 to 8; above 2 the refined x2 image is resampled bicubically.
    psf_sigma_px : float
        Gaussian optical PSF sigma in input pixels: the MAP solver's forward model and an input of the CNN (trained
        on 0.2-0.7 px).
    max_shift_px : float, optional
        Largest inter-frame offset accepted by the registration (default: a quarter of the shorter side).
    weights : str or Path
        Checkpoint; default the committed ``weights/map_refine_x2.pt``.
    device : str or torch.device, optional
        Default CUDA when available, else CPU (the MAP solver and the CNN).

    Returns
    -------
    ndarray
        (H * scale, W * scale) float32 image in the input's intensity scale.

    Raises
    ------
    ValueError
        For a bad burst or scale, naming the argument; :class:`processing.superres.RegistrationError` when a frame
        cannot be registered.

    References
    ----------
    S. Farsiu, M. D. Robinson, M. Elad, P. Milanfar, "Fast and robust multiframe super resolution", IEEE TIP
    13(10), 2004 (the fusion); K. Zhang, W. Zuo, L. Zhang, "FFDNet: toward a fast and flexible solution for CNN-based
    image denoising", IEEE TIP 27(9), 2018 (pixel-unshuffled input, noise level as a channel); W. Shi et al.,
    "Real-time single image and video super-resolution using an efficient sub-pixel convolutional neural network",
    CVPR 2016 (pixel shuffle); seed 000, section III (multi-frame fusion by a network, eq. 2).
    """
    stack = check_burst(frames)
    scale = check_scale(scale)
    if not (np.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        raise ValueError(f"psf_sigma_px out of range, got {psf_sigma_px!r}")
    dev = resolve_device(device)
    key = (str(Path(weights).resolve()), str(dev))
    if key not in _CACHE:
        model = load_model(weights, dev)
        _CACHE[key] = model.to(memory_format=torch.channels_last) if dev.type == "cpu" else model
    model = _CACHE[key]
    lo, span = normalise(stack)
    units = (stack - np.float32(lo)) / np.float32(span)
    estimate = map_super_resolve(units, register(units, max_shift_px=max_shift_px), NET_SCALE,
                                 psf_sigma_px=psf_sigma_px, device=dev)
    with torch.inference_mode():
        out = refine(model, torch.from_numpy(estimate).to(dev), psf_sigma_px)
    image = out.float().cpu().numpy() * np.float32(span) + np.float32(lo)
    if scale != NET_SCALE:
        rows, cols = stack.shape[1:]
        image = cv2.resize(image, (cols * scale, rows * scale), interpolation=cv2.INTER_CUBIC)
    return image.astype(np.float32)
