// Colour map, tick placement and small statistics shared by the depth map, the profile and the 3D view.

// OpenCV's COLORMAP_VIRIDIS (what depth.png uses) at 17 evenly spaced stops, interpolated linearly.
const VIRIDIS = "440154,48186a,472d7b,424086,3b528b,33638d,2c728e,26828e,21918c,1f9f88,27ad81,3dbc74,5cc863,81d34d,aadc32,d5e21a,fde725"
  .split(",").map((h) => [0, 2, 4].map((i) => parseInt(h.slice(i, i + 2), 16)));

export const INVALID_RGB = [128, 128, 128];

// t in 0..1 -> [r, g, b]
export function viridis(t) {
  const u = Math.min(1, Math.max(0, t)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(u));
  const f = u - i;
  return VIRIDIS[i].map((c, k) => Math.round(c + f * (VIRIDIS[i + 1][k] - c)));
}

export function finiteSorted(values) {
  const out = [];
  for (const v of values) if (Number.isFinite(v)) out.push(v);
  return Float64Array.from(out).sort();
}

// Linear-interpolated percentile (numpy's default) of an ascending array.
export function percentile(sorted, q) {
  if (!sorted.length) return NaN;
  const pos = (q / 100) * (sorted.length - 1);
  const i = Math.floor(pos);
  return i + 1 < sorted.length ? sorted[i] + (pos - i) * (sorted[i + 1] - sorted[i]) : sorted[i];
}

export function median(values) {
  return percentile(finiteSorted(values), 50);
}

// Ticks on a 1-2-5 grid covering lo..hi, about `count` of them.
export function ticks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / count;
  const exp = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map((m) => m * exp).find((s) => s >= raw);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

export function fmt(value, digits = 2) {
  return Number.isFinite(value) ? value.toFixed(digits) : "—";
}

// A canvas whose backing store matches its displayed size (sharp lines on any screen); returns its 2D context
// scaled to CSS pixels.
export function fitCanvas(canvas) {
  const ratio = window.devicePixelRatio || 1;
  const { width, height } = canvas.getBoundingClientRect();
  canvas.width = Math.max(1, Math.round(width * ratio));
  canvas.height = Math.max(1, Math.round(height * ratio));
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return { ctx, width, height };
}
