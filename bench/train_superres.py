"""Train the MAP-refinement network of ``method="network"`` on simulated bursts of real photographs (CPU).

    .venv/bin/python bench/train_superres.py --seed 0 --threads 1 --out processing/superres/weights/map_refine_x2.pt

Two phases, both seeded and bounded by ``--time-limit-s``:

1. Data: ``--bursts`` random crops of the training sources (bench/superres_data.py: the photographs that installed
   wheels ship and the simulator's procedural textures, never the held-out images; the textures drawn with
   probability ``--texture-share``, the photographs uniformly), rotated by multiples of 45 degrees, flipped and
   rescaled in contrast; each becomes a 4-frame burst through the forward model (offsets uniform in +-1.5 px, PSF
   sigma uniform in 0.2-0.7 px) and the simulator's sensor at 40-100 % illumination, is registered by
   ``processing.superres.register`` and fused by the MAP solver at x2 with its true PSF: exactly what
   ``network_super_resolve`` computes before the CNN. Bursts that cannot be registered are replaced. The
   ``--val-images`` (training photographs, left out of the training bursts) give ``--val-bursts`` validation
   bursts the same way.
2. Training: random 64 x 64 px crops of (estimate, ground truth) pairs, rotated by multiples of 90 degrees and
   flipped (the degradation is isotropic), batch ``--batch``; L1 loss; Adam with a cosine learning rate over
   ``--steps`` or over the time left, whichever ends first (so a busy machine still anneals; the checkpoint records
   the steps done). Every ``--val-every`` steps the network refines the validation estimates; the checkpoint kept
   is the one whose worst validation image gains most over the MAP estimate (mean PSNR gain per image), since
   the goal is to beat the classical solver on every image, not on the mean.
"""

from __future__ import annotations

import argparse
import json
import math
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

from processing.superres import RegistrationError, map_super_resolve, register  # noqa: E402
from processing.superres.network import NET_SCALE, MapRefiner, normalise  # noqa: E402

N_FRAMES = 4
CROP_HR_PX = 64


def sample_burst(srcs, rng: np.random.Generator, patch_lr: int, p: np.ndarray | None):
    """(source name, estimate, ground truth, sigma): a random burst fused by the MAP solver, in network units."""
    name, im = srcs[rng.choice(len(srcs), p=p)]
    shifts = rng.uniform(-1.5, 1.5, (N_FRAMES, 2))
    shifts[0] = 0.0
    sigma = float(rng.uniform(0.2, 0.7))
    m = int(np.ceil(np.abs(shifts).max() + 3 * sigma)) + 2
    size = (patch_lr + 2 * m) * NET_SCALE
    big = int(np.ceil(size * 1.5))  # a 45-degree rotation leaves no corners empty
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
    hr = np.clip(crop[o:o + size, o:o + size] * rng.uniform(0.6, 1.0) + rng.uniform(0.0, 0.2), 0.0, 1.0)
    frames, gt = make_burst(np.ascontiguousarray(hr, dtype=np.float32), shifts, NET_SCALE, sigma, rng,
                            illumination=rng.uniform(0.4, 1.0))
    lo, span = normalise(frames)
    frames = (frames - np.float32(lo)) / np.float32(span)
    estimate = map_super_resolve(frames, register(frames), NET_SCALE, psf_sigma_px=sigma)
    return name, estimate, (gt - np.float32(lo)) / np.float32(span), sigma


def make_dataset(srcs, rng, n: int, patch_lr: int, deadline: float, p: np.ndarray | None = None):
    names, estimates, truths, sigmas, refused = [], [], [], [], 0
    while len(estimates) < n and time.monotonic() < deadline:
        try:
            name, est, gt, sigma = sample_burst(srcs, rng, patch_lr, p)
        except RegistrationError:  # a flat crop: nothing to register, as a real burst of it would be refused
            refused += 1
            continue
        names.append(name)
        estimates.append(est.astype(np.float16))
        truths.append(gt.astype(np.float16))
        sigmas.append(sigma)
    return names, np.stack(estimates), np.stack(truths), np.array(sigmas, np.float32), refused


def source_weights(srcs, texture_share: float) -> np.ndarray:
    """Draw probabilities: ``texture_share`` for the procedural textures together, the rest for the photographs."""
    is_tex = np.array([name.startswith("texture") for name, _ in srcs])
    return np.where(is_tex, texture_share / is_tex.sum(), (1.0 - texture_share) / (~is_tex).sum())


def validation_gains(model, names, estimates, truths, sigmas) -> dict[str, float]:
    """Mean PSNR gain (dB) of the refined over the MAP estimate per validation image, 8 px borders cropped."""
    c = 8
    with torch.no_grad():
        x = torch.from_numpy(estimates.astype(np.float32))[:, None]
        out = model(x, torch.from_numpy(sigmas))[:, 0].numpy()
    gt = truths.astype(np.float32)

    def psnr(e):
        return -10 * np.log10(np.mean((e[:, c:-c, c:-c] - gt[:, c:-c, c:-c]) ** 2, axis=(1, 2)))

    gain = psnr(out) - psnr(x[:, 0].numpy())
    return {n: round(float(gain[[m == n for m in names]].mean()), 3) for n in sorted(set(names))}


def batch(estimates, truths, sigmas, rng, n: int):
    side = estimates.shape[-1]
    xs, ys = [], []
    idx = rng.integers(len(estimates), size=n)
    for i in idx:
        r, c = (int(v) for v in rng.integers(0, side - CROP_HR_PX + 1, 2) & ~1)  # even: keep the 2x2 phase
        pair = np.stack([estimates[i], truths[i]])[:, r:r + CROP_HR_PX, c:c + CROP_HR_PX]
        pair = np.rot90(pair, int(rng.integers(4)), axes=(1, 2))
        if rng.random() < 0.5:
            pair = pair[:, :, ::-1]
        xs.append(pair[0])
        ys.append(pair[1])
    x = torch.from_numpy(np.stack(xs).astype(np.float32))[:, None]
    y = torch.from_numpy(np.stack(ys).astype(np.float32))[:, None]
    return x, y, torch.from_numpy(sigmas[idx])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("processing/superres/weights/map_refine_x2.pt"))
    ap.add_argument("--bursts", type=int, default=2400, help="training bursts simulated and fused")
    ap.add_argument("--patch-lr", type=int, default=64, help="burst frame side, input px (estimate: 2x)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--channels", type=int, default=32)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--texture-share", type=float, default=0.15, help="probability of a procedural texture")
    ap.add_argument("--val-images", default="coins,grace_hopper,gravel",
                    help="training photographs held back for the validation that picks the checkpoint")
    ap.add_argument("--val-bursts", type=int, default=48)
    ap.add_argument("--val-every", type=int, default=250, help="steps between validations")
    ap.add_argument("--time-limit-s", type=float, default=3300.0, help="both phases within this budget")
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t0 = time.monotonic()
    val_names = set(args.val_images.split(","))
    everything = sources(heldout=False)
    srcs = [s for s in everything if s[0] not in val_names]
    val_srcs = [s for s in everything if s[0] in val_names]
    if len(val_srcs) != len(val_names):
        ap.error(f"--val-images: not all of {sorted(val_names)} are training sources")
    # The data may take at most half of the budget; the validation bursts come first, so every run has them.
    deadline = t0 + 0.5 * args.time_limit_s
    val = make_dataset(val_srcs, rng, args.val_bursts, args.patch_lr, deadline)
    _, estimates, truths, sigmas, refused = make_dataset(srcs, rng, args.bursts, args.patch_lr, deadline,
                                                         source_weights(srcs, args.texture_share))
    t_data = time.monotonic() - t0
    print(json.dumps({"bursts": len(estimates), "refused": refused, "val_bursts": len(val[0]),
                      "t_s": round(t_data, 1)}), flush=True)
    model = MapRefiner(channels=args.channels, n_blocks=args.blocks)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    done, log, best = 0, [], {"step": 0, "worst_gain_db": 0.0, "gains_db": {}}  # untrained = the MAP estimate
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    t_train, t_end = time.monotonic(), t0 + args.time_limit_s

    def validate(step: int) -> None:
        nonlocal best_state
        gains = validation_gains(model, *val[:4])
        worst = min(gains.values())
        print(json.dumps({"step": step, "val_gain_db": gains, "t_s": round(time.monotonic() - t0, 1)}), flush=True)
        if worst > best["worst_gain_db"]:
            best.update(step=step, worst_gain_db=round(worst, 3), gains_db=gains)
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    for step in range(args.steps):
        progress = max(step / args.steps, (time.monotonic() - t_train) / (t_end - t_train))
        if progress >= 1.0:
            break
        if step and step % args.val_every == 0:
            validate(step)
        for g in opt.param_groups:
            g["lr"] = args.lr * 0.5 * (1 + math.cos(math.pi * progress))
        x, y, sigma = batch(estimates, truths, sigmas, rng, args.batch)
        out = model(x, sigma)
        loss = F.l1_loss(out, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        done += 1
        if step % 100 == 0:
            log.append({"step": step, "loss": round(loss.item(), 5), "map_loss": round(F.l1_loss(x, y).item(), 5),
                        "t_s": round(time.monotonic() - t0, 1)})
            print(json.dumps(log[-1]), flush=True)
    validate(done)
    elapsed = time.monotonic() - t0
    meta = {"command": " ".join(["bench/train_superres.py"] + (argv if argv is not None else sys.argv[1:])),
            "seed": args.seed, "bursts": len(estimates), "bursts_refused": refused, "data_time_s": round(t_data, 1),
            "steps_planned": args.steps, "steps_done": done, "batch": args.batch, "train_time_s": round(elapsed, 1),
            "threads": args.threads, "torch": str(torch.__version__), "load_avg_1min_end": os.getloadavg()[0],
            "texture_share": args.texture_share, "val_images": sorted(val_names), "val_bursts": len(val[0]),
            "chosen": best}
    ckpt = {"channels": args.channels, "n_blocks": args.blocks, "scale": NET_SCALE, "n_frames": N_FRAMES,
            "state_dict": best_state, "meta": meta}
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
