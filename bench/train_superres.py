"""Train seed 000's multi-frame super-resolution network on simulated bursts (CPU, bounded threads).

    .venv/bin/python bench/train_superres.py --seed 0 --out processing/superres/weights/mfsr_x2.pt

Supervised at x2 (seed 000, section III-B/C): random high-resolution patches of the training sources
(bench/superres_data.py: scikit-image's bundled images and the simulator's procedural textures, never the
held-out ones), rotated by multiples of 45 degrees and flipped, turned into 4-frame bursts by the forward model
with random sub-pixel offsets and PSF, exposed by the simulator's sensor; then, as augmentation, extra Gaussian
noise, local mosaic and local blur on random regions of random frames. Loss: L1 + L1 of the x/y gradients
(eq. 2), + 0.01 x a perceptual term only if ``--perceptual FILE`` names a TorchScript feature extractor the user
supplies (nothing is downloaded), + an L1 term on the registration network's translation against the true offset
(ground truth the simulation has; it makes the registration branch learn in few steps). Then fine-tuning on bursts
without the augmentation noise (sensor noise only), as the seed fine-tunes on the original data.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from superres_data import make_burst, sources  # noqa: E402

from processing.superres.network import MultiFrameSR, theta_from_shifts  # noqa: E402

SCALE = 2
N_FRAMES = 4


def sample(srcs, rng, patch_lr: int, augment: bool):
    _, im = srcs[rng.integers(len(srcs))]
    shifts = rng.uniform(-1.5, 1.5, (N_FRAMES, 2))
    shifts[0] = 0.0
    sigma = rng.uniform(0.2, 0.7)
    m = int(np.ceil(np.abs(shifts).max() + 3 * sigma)) + 2
    size = (patch_lr + 2 * m) * SCALE
    # Crop 1.5x larger so a 45-degree rotation leaves no corners empty.
    big = int(np.ceil(size * 1.5))
    if min(im.shape) < big:
        im = cv2.resize(im, None, fx=big / min(im.shape) + 0.01, fy=big / min(im.shape) + 0.01,
                        interpolation=cv2.INTER_CUBIC)
    r, c = rng.integers(0, im.shape[0] - big + 1), rng.integers(0, im.shape[1] - big + 1)
    crop = im[r:r + big, c:c + big]
    angle = 45.0 * rng.integers(8)
    if angle % 90:
        rot = cv2.getRotationMatrix2D(((big - 1) / 2, (big - 1) / 2), angle, 1.0)
        crop = cv2.warpAffine(crop, rot, (big, big), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT101)
    else:
        crop = np.rot90(crop, int(angle // 90))
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    o = (big - size) // 2
    hr = np.ascontiguousarray(crop[o:o + size, o:o + size])
    hr = np.clip(hr * rng.uniform(0.6, 1.0) + rng.uniform(0.0, 0.2), 0.0, 1.0).astype(np.float32)
    frames, gt = make_burst(hr, shifts, SCALE, sigma, rng, illumination=rng.uniform(0.4, 1.0))
    if augment:
        frames = degrade_regions(frames, rng)
    return frames, gt, shifts


def degrade_regions(frames, rng):
    """Seed 000's augmentation: Gaussian noise, local mosaic and local blur, at random places and levels."""
    frames = frames.copy()
    n, h, w = frames.shape
    if rng.random() < 0.5:
        frames += rng.normal(0.0, rng.uniform(0.0, 0.03), frames.shape).astype(np.float32)
    for kind in ("mosaic", "blur"):
        if rng.random() < 0.3:
            k = rng.integers(n)
            rh, rw = rng.integers(h // 4, h // 2 + 1), rng.integers(w // 4, w // 2 + 1)
            r, c = rng.integers(0, h - rh + 1), rng.integers(0, w - rw + 1)
            region = frames[k, r:r + rh, c:c + rw]
            if kind == "mosaic":
                b = int(rng.integers(2, 4))
                small = cv2.resize(region, (max(rw // b, 1), max(rh // b, 1)), interpolation=cv2.INTER_AREA)
                region[...] = cv2.resize(small, (rw, rh), interpolation=cv2.INTER_NEAREST)
            else:
                region[...] = cv2.GaussianBlur(region, (0, 0), rng.uniform(0.7, 2.0))
    return frames


def batch(srcs, rng, n, patch_lr, augment):
    xs, ys, ts = [], [], []
    for _ in range(n):
        frames, gt, shifts = sample(srcs, rng, patch_lr, augment)
        lo, hi = np.percentile(frames[0], [0.5, 99.5])
        span = max(float(hi - lo), 1e-3)
        xs.append((frames - lo) / span)
        ys.append((gt - lo) / span)
        ts.append(shifts[1:])
    x = torch.from_numpy(np.stack(xs).astype(np.float32))
    y = torch.from_numpy(np.stack(ys).astype(np.float32))[:, None]
    t = theta_from_shifts(torch.from_numpy(np.stack(ts).astype(np.float32)), (patch_lr, patch_lr))
    return x, y, t


def grad_l1(a, b):
    return ((a[..., :, 1:] - a[..., :, :-1]) - (b[..., :, 1:] - b[..., :, :-1])).abs().mean() + \
        ((a[..., 1:, :] - a[..., :-1, :]) - (b[..., 1:, :] - b[..., :-1, :])).abs().mean()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("processing/superres/weights/mfsr_x2.pt"))
    ap.add_argument("--steps", type=int, default=3000, help="steps with augmentation noise")
    ap.add_argument("--finetune-steps", type=int, default=600, help="steps on bursts without augmentation noise")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--patch-lr", type=int, default=32, help="input patch side (output is 2x)")
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--time-limit-s", type=float, default=2400.0, help="stop both phases within this budget")
    ap.add_argument("--perceptual", type=Path, default=None, help="TorchScript feature extractor (e.g. VGG)")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    srcs = sources(heldout=False)
    model = MultiFrameSR(channels=args.channels)
    phi = torch.jit.load(str(args.perceptual)).eval() if args.perceptual else None
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    total = args.steps + args.finetune_steps
    t0 = time.monotonic()
    log = []
    done = 0
    finetune = False
    for step in range(total):
        # Fine-tuning starts after --steps, or when its share of the time budget is all that is left.
        if not finetune and (step >= args.steps or
                             time.monotonic() - t0 > args.time_limit_s * (1 - args.finetune_steps / total)):
            finetune, args.steps = True, step
            for g in opt.param_groups:
                g["lr"] = args.lr * 0.2
        elif not finetune and step and step % max(args.steps // 4, 1) == 0:
            for g in opt.param_groups:
                g["lr"] *= 0.5
        if time.monotonic() - t0 > args.time_limit_s:
            break
        x, y, t = batch(srcs, rng, args.batch, args.patch_lr, augment=not finetune)
        out, theta = model(x, SCALE)
        loss = F.l1_loss(out, y) + grad_l1(out, y) + 0.1 * (theta - t).abs().mean() * args.patch_lr / 2
        if phi is not None:
            loss = loss + 0.01 * F.mse_loss(phi(out.expand(-1, 3, -1, -1)), phi(y.expand(-1, 3, -1, -1)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        done += 1
        if step % 50 == 0:
            reg_px = float((theta.detach() - t).abs().mean()) * args.patch_lr / 2
            log.append({"step": step, "loss": round(float(loss), 5), "reg_err_px": round(reg_px, 4),
                        "finetune": finetune, "t_s": round(time.monotonic() - t0, 1)})
            print(json.dumps(log[-1]), flush=True)
    elapsed = time.monotonic() - t0
    meta = {"command": " ".join(["bench/train_superres.py"] + (argv if argv is not None else sys.argv[1:])),
            "seed": args.seed, "steps_noisy": args.steps, "steps_total": done, "batch": args.batch,
            "patch_lr": args.patch_lr, "train_time_s": round(elapsed, 1), "threads": args.threads,
            "torch": str(torch.__version__)}
    ckpt = {"channels": args.channels, "n_blocks": model.n_blocks, "scale": SCALE, "n_frames": N_FRAMES,
            "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()}, "meta": meta}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.out.parent, suffix=".tmp")
    os.close(fd)
    torch.save(ckpt, tmp)
    os.chmod(tmp, 0o644)
    os.replace(tmp, args.out)
    print(json.dumps({"saved": str(args.out), **meta}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
