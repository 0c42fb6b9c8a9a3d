// The point cloud in 3D on a 2D canvas: orthographic projection with a depth buffer, coloured by height.
// Drag rotates, the wheel or a two-finger pinch zooms; the z scale exaggerates heights for shallow parts.

import { INVALID_RGB, viridis } from "./plot.js";

const MAX_POINTS = 250000;

export class CloudView {
  constructor(canvas, cloud, { lo, hi }) {
    this.canvas = canvas;
    this.lo = lo;
    this.hi = hi;
    // Thin evenly rather than randomly, so the same cloud always looks the same.
    const stride = Math.max(1, Math.ceil(cloud.count / MAX_POINTS));
    const n = Math.floor(cloud.count / stride);
    this.points = new Float32Array(3 * n);
    const mean = [0, 0, 0];
    for (let i = 0; i < n; i++) {
      const j = i * stride;
      this.points.set([cloud.x[j], cloud.y[j], cloud.z[j]], 3 * i);
      mean[0] += cloud.x[j] / n; mean[1] += cloud.y[j] / n; mean[2] += cloud.z[j] / n;
    }
    this.centre = mean;
    let radius = 1e-9;
    for (let i = 0; i < n; i++) {
      radius = Math.max(radius, Math.hypot(this.points[3 * i] - mean[0], this.points[3 * i + 1] - mean[1]));
    }
    this.radius = radius;
    this.count = n;
    this.yaw = -0.6;
    this.pitch = 0.9;
    this.zoom = 1;
    this.zScale = 1;
    this.listeners = new AbortController(); // see DepthView: the next result's view binds the canvas afresh
    this.bind();
    this.draw();
  }

  destroy() {
    this.listeners.abort();
  }

  setZScale(value) {
    this.zScale = value;
    this.draw();
  }

  bind() {
    const signal = this.listeners.signal;
    const pointers = new Map();
    let pinch = 0;
    this.canvas.addEventListener("pointerdown", (e) => {
      this.canvas.setPointerCapture(e.pointerId);
      pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
    }, { signal });
    this.canvas.addEventListener("pointermove", (e) => {
      const last = pointers.get(e.pointerId);
      if (!last) return;
      pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
      if (pointers.size === 1) {
        this.yaw += (e.clientX - last.x) * 0.01;
        this.pitch = Math.min(Math.PI, Math.max(0, this.pitch + (e.clientY - last.y) * 0.01));
      } else if (pointers.size === 2) {
        const [a, b] = [...pointers.values()];
        const distance = Math.hypot(a.x - b.x, a.y - b.y);
        if (pinch) this.zoom = Math.min(20, Math.max(0.2, this.zoom * (distance / pinch)));
        pinch = distance;
      }
      this.draw();
    }, { signal });
    const end = (e) => { pointers.delete(e.pointerId); pinch = 0; };
    this.canvas.addEventListener("pointerup", end, { signal });
    this.canvas.addEventListener("pointercancel", end, { signal });
    this.canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.zoom = Math.min(20, Math.max(0.2, this.zoom * Math.exp(-e.deltaY * 0.001)));
      this.draw();
    }, { passive: false, signal });
    window.addEventListener("resize", () => this.draw(), { signal });
  }

  draw() {
    const rect = this.canvas.getBoundingClientRect();
    const w = Math.max(1, Math.round(rect.width));
    const h = Math.max(1, Math.round(rect.height));
    this.canvas.width = w;
    this.canvas.height = h;
    const ctx = this.canvas.getContext("2d");
    const image = ctx.createImageData(w, h);
    const zbuf = new Float32Array(w * h).fill(-Infinity);
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw);
    const cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    const scale = (0.45 * Math.min(w, h) * this.zoom) / this.radius;
    const splat = Math.max(1, Math.round(scale * 0.8 * Math.sqrt((Math.PI * this.radius ** 2) / this.count)));
    const [mx, my, mz] = this.centre;
    for (let i = 0; i < this.count; i++) {
      const x = this.points[3 * i] - mx;
      const y = -(this.points[3 * i + 1] - my); // image rows grow downwards; the object's y grows upwards
      const zRaw = this.points[3 * i + 2];
      const z = (zRaw - mz) * this.zScale;
      // Turn about the vertical (z) axis, then tilt about the screen's horizontal axis.
      const xr = cy * x - sy * y;
      const yr = sy * x + cy * y;
      const up = cp * z + sp * yr;
      const toward = -sp * z + cp * yr;
      const u = Math.round(w / 2 + xr * scale);
      const v = Math.round(h / 2 - up * scale);
      const depth = -toward;
      const rgb = Number.isFinite(zRaw) ? viridis((zRaw - this.lo) / (this.hi - this.lo)) : INVALID_RGB;
      for (let dv = 0; dv < splat; dv++) {
        for (let du = 0; du < splat; du++) {
          const px = u + du, py = v + dv;
          if (px < 0 || py < 0 || px >= w || py >= h) continue;
          const k = py * w + px;
          if (depth <= zbuf[k]) continue;
          zbuf[k] = depth;
          image.data[4 * k] = rgb[0];
          image.data[4 * k + 1] = rgb[1];
          image.data[4 * k + 2] = rgb[2];
          image.data[4 * k + 3] = 255;
        }
      }
    }
    ctx.putImageData(image, 0, 0);
  }
}
