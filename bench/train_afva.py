"""Train the AFVA prior (processing/afva_prior.pt) on simulated Z-sweeps over real photographs (issue 16).

Run from the repository root (one torch thread; the record of the run goes into the weights file)::

    .venv/bin/python bench/train_afva.py                      # the committed prior
    .venv/bin/python bench/train_afva.py --steps 50 --samples 20 --out /tmp/prior.pt   # a smoke run

Data: ``--samples`` sweeps of 64 x 64 px rendered by drivers/sim (its optics and sensor defaults) over random
surfaces (tilted planes, straight steps at any angle, smooth relief, frusta, V-grooves, spherical caps, each with
a random tilt half the time), Z step 2-4.5 µm, textured with a random crop, scale, orientation, contrast
(0.04-0.9) and mean albedo of one of the photographs in ``TEXTURES``: the pictures that scikit-image and
matplotlib ship, *without* any of bench/realtex_data.py's held-out textures (nor their near-copies: clock_motion,
motorcycle_right, cat = chelsea) and without the simulator's procedural texture, so both benchmarks
(bench/bench_afva.py on procedural textures, bench/bench_realtex.py's held-out photos) test on textures the prior
never saw. A tenth of the sweeps (other surfaces and noise, same texture list) are the validation set.

Loss: :func:`processing.afva.prior_loss` (cross-entropy against a Gaussian of one slice around the true depth plus
the L1 error of the three-point Gaussian fit), on textured pixels; Adam, cosine-decayed step size, two sweeps per
step, random flips and transposes.
"""

from __future__ import annotations

import argparse
import datetime
import gzip
import os
import sys
import time
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import skimage.data
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import realtex_data  # noqa: E402
from drivers.sim import render_focus_stack  # noqa: E402
from drivers.sim.surfaces import Surface, make_albedo  # noqa: E402
from processing._box import box_mean  # noqa: E402
from processing.afva import PRIOR_PATH, AfvaNet, focus_features, gaussian_fit_depth, prior_loss  # noqa: E402
from processing.export import atomic_path  # noqa: E402

PX_UM = 0.69
SIDE = 64
_SKIMAGE = Path(skimage.data.__file__).parent
_MPL = Path(matplotlib.get_data_path()) / "sample_data"
# (name, file): every picture of the two wheels that is not held out in bench/realtex_data.py.
TEXTURES = {
    "astronaut": _SKIMAGE / "astronaut.png", "brick": _SKIMAGE / "brick.png", "camera": _SKIMAGE / "camera.png",
    "coins": _SKIMAGE / "coins.png", "grass": _SKIMAGE / "grass.png", "moon": _SKIMAGE / "moon.png",
    "horse": _SKIMAGE / "horse.png", "logo": _SKIMAGE / "logo.png",
    "microaneurysms": _SKIMAGE / "microaneurysms.png", "phantom": _SKIMAGE / "phantom.png",
    "color": _SKIMAGE / "color.png", "chessboard": _SKIMAGE / "chessboard_GRAY.png",
    "lfw_subset": _SKIMAGE / "lfw_subset.npy", "grace_hopper": _MPL / "grace_hopper.jpg",
    "minduka": _MPL / "Minduka_Present_Blue_Pack.png", "logo2": _MPL / "logo2.png",
    "s1045_mri": _MPL / "s1045.ima.gz", "topobathy": _MPL / "topobathy.npz",
    "jacksboro_dem": _MPL / "jacksboro_fault_dem.npz",
}
assert not set(TEXTURES) & set(realtex_data.HELD_OUT)


def load_texture(name: str) -> np.ndarray:
    """The picture as float32 grey, at least 2 x SIDE on each side (tiled by reflection)."""
    path = TEXTURES[name]
    if path.suffix == ".npy":  # 200 faces of 25 x 25: a 10 x 20 mosaic
        faces = np.load(path).astype(np.float32)
        image = faces.reshape(10, 20, 25, 25).transpose(0, 2, 1, 3).reshape(250, 500)
    elif path.suffix == ".npz":  # elevation maps, shaded as their slope magnitude shows texture
        data = np.load(path)
        elevation = (data["topo"] if "topo" in data else data["elevation"]).astype(np.float32)
        gy, gx = np.gradient(elevation)
        image = np.hypot(gx, gy)
    elif path.name.endswith(".ima.gz"):  # 256 x 256 big-endian uint16 MRI slice
        image = np.frombuffer(gzip.open(path).read(), ">u2").reshape(256, 256).astype(np.float32)
    else:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    need = 2 * SIDE
    pad = (max(0, need - image.shape[0]), max(0, need - image.shape[1]))
    return cv2.copyMakeBorder(image, 0, pad[0], 0, pad[1], cv2.BORDER_REFLECT_101)


def random_height(rng: np.random.Generator) -> np.ndarray:
    """Heights (µm) of one random surface on the SIDE x SIDE grid."""
    yy, xx = (np.indices((SIDE, SIDE), dtype=np.float64) - SIDE / 2) * PX_UM
    angle = rng.uniform(0, np.pi)
    u = xx * np.cos(angle) + yy * np.sin(angle)  # coordinate across a random direction
    kind = rng.choice(["plane", "step", "smooth", "frusta", "grooves", "cap"])
    if kind == "plane":
        h = rng.uniform(-0.6, 0.6) * xx + rng.uniform(-0.6, 0.6) * yy
    elif kind == "step":
        h = np.where(u > rng.uniform(-12, 12), rng.uniform(4, 40), 0.0)
    elif kind == "smooth":
        noise = cv2.GaussianBlur(rng.standard_normal((SIDE, SIDE)), (0, 0), rng.uniform(3, 15))
        h = rng.uniform(4, 30) * (noise - noise.min()) / max(float(np.ptp(noise)), 1e-12)
    elif kind == "frusta":
        pitch = rng.uniform(20, 60)
        v = -xx * np.sin(angle) + yy * np.cos(angle)
        d = np.maximum(np.abs((u % pitch) / pitch - 0.5), np.abs((v % pitch) / pitch - 0.5)) * 2
        top = rng.uniform(0.1, 0.5)
        h = rng.uniform(5, 30) * np.clip((1 - d) / (1 - top), 0, 1)
    elif kind == "grooves":
        pitch = rng.uniform(20, 60)
        d = np.abs((u % pitch) / pitch - 0.5) * 2
        h = -rng.uniform(5, 30) * np.clip(1 - d / rng.uniform(0.4, 1.0), 0, 1)
    else:
        r = rng.uniform(25, 80)
        cap = rng.uniform(5, min(30, r))
        cx, cy = rng.uniform(-10, 10, 2)
        h = np.sqrt(np.maximum(r * r - (xx - cx) ** 2 - (yy - cy) ** 2, (r - cap) ** 2)) - (r - cap)
    if kind != "plane" and rng.random() < 0.5:
        h = h + rng.uniform(-0.3, 0.3) * xx + rng.uniform(-0.3, 0.3) * yy
    return h


def sample(rng: np.random.Generator, textures: dict[str, np.ndarray]) -> dict:
    """One training sweep: features, true depth in slice units, the mask of pixels that count."""
    height = random_height(rng)
    name = rng.choice(sorted(textures))
    image = textures[name]
    zoom = rng.uniform(0.5, 2.0)
    side = int(np.ceil(SIDE / zoom)) + 1
    r0 = rng.integers(0, image.shape[0] - side + 1)
    c0 = rng.integers(0, image.shape[1] - side + 1)
    crop = cv2.resize(image[r0:r0 + side, c0:c0 + side], (SIDE, SIDE), interpolation=cv2.INTER_LINEAR)
    crop = np.rot90(crop, rng.integers(4)).copy()
    albedo, textured = make_albedo((SIDE, SIDE), PX_UM, texture=crop, contrast=rng.uniform(0.04, 0.9),
                                   mean_albedo=rng.uniform(0.3, 0.7))
    surface = Surface(height_um=height, albedo=albedo, px_um=PX_UM, textured=textured, name=str(name))
    dz = rng.uniform(2.0, 4.5)
    margin = rng.uniform(6.0, 12.0)
    z = np.arange(height.min() - margin, height.max() + margin + 1e-9, dz)
    stack = render_focus_stack(surface, z, seed=int(rng.integers(2**31))).stack
    truth = (height - z[0]) / dz
    # Only points whose in-focus image has texture (reflectance spread over the 15 px input window of at least
    # 1 %, about the shot noise of a mid-grey pixel at the sensor defaults) have a depth to learn.
    a = albedo.astype(np.float32)
    spread = np.sqrt(np.maximum(box_mean(a * a, 15) - box_mean(a, 15) ** 2, 0.0))
    return dict(features=torch.from_numpy(focus_features(stack)), truth=torch.from_numpy(truth.astype(np.float32)),
                mask=torch.from_numpy(textured & (spread >= 0.01)))


def fit_error(net: AfvaNet, data: list[dict]) -> float:
    """Mean |Gaussian-fit depth - truth| (slices) over the masked pixels of ``data``."""
    with torch.no_grad():
        err = [((gaussian_fit_depth(net(d["features"])) - d["truth"]).abs()[d["mask"]]) for d in data]
    return float(torch.cat(err).mean())


def augment(d: dict, rng: np.random.Generator) -> dict:
    out = dict(d)
    if rng.random() < 0.5:
        out = {k: v.flip(-1) for k, v in out.items()}
    if rng.random() < 0.5:
        out = {k: v.flip(-2) for k, v in out.items()}
    if rng.random() < 0.5:
        out = {k: v.transpose(-1, -2) for k, v in out.items()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--channels", type=int, default=8)
    parser.add_argument("--seed", type=int, default=16)
    parser.add_argument("--out", type=Path, default=PRIOR_PATH)
    args = parser.parse_args()
    torch.set_num_threads(1)
    started_utc = f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M}"
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    textures = {name: load_texture(name) for name in TEXTURES}
    data = [sample(rng, textures) for _ in range(args.samples)]
    n_val = max(1, args.samples // 10)
    val, train = data[:n_val], data[n_val:]
    render_s = time.perf_counter() - t0
    print(f"{len(data)} sweeps rendered in {render_s:.0f} s", flush=True)

    net = AfvaNet(args.channels)
    box_error = fit_error(net, val)  # the untrained network is box aggregation
    optimiser = torch.optim.Adam(net.parameters(), lr=args.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, args.steps)
    for step in range(args.steps):
        batch = [augment(train[i], rng) for i in rng.integers(0, len(train), args.batch)]
        loss = sum(prior_loss(net(d["features"]), d["truth"], d["mask"]) for d in batch) / len(batch)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % 200 == 0 or step == args.steps - 1:
            print(f"step {step} loss {float(loss.detach()):.4f} val fit error {fit_error(net, val):.4f} slices "
                  f"(box {box_error:.4f}) {time.perf_counter() - t0:.0f} s", flush=True)
    record = dict(channels=args.channels, seed=args.seed, samples=args.samples, steps=args.steps, batch=args.batch,
                  lr=args.lr, started_utc=started_utc, train_s=round(time.perf_counter() - t0, 1),
                  torch=str(torch.__version__), threads=1, textures=sorted(TEXTURES),
                  command="python bench/train_afva.py " + " ".join(sys.argv[1:]),
                  val_fit_error_slices=round(fit_error(net, val), 4), val_box_fit_error_slices=round(box_error, 4))
    with atomic_path(args.out) as tmp:
        torch.save(dict(state_dict=net.state_dict(), record=record), tmp)
    print(record, flush=True)


if __name__ == "__main__":
    main()
