// The burst's registered offsets as a scatter plot: where each frame's content lay against frame 0 (dx right,
// dy down, as on the image), one scale on both axes so the shape of the jitter is not distorted. Consecutive
// frames are joined faintly: the path is the vibration sampled at the frame times (seed 000's jitter analysis).

import { fitCanvas, fmt, ticks } from "./plot.js";

const MARGIN = { left: 44, right: 12, top: 12, bottom: 36 };
export const MARKER_RGB = [24, 100, 171];
const MARKER_RADIUS_PX = 4;

// offsets: report.json burst.registration.offsets_px ([{frame, t_s, dx_px, dy_px}]).
export function drawOffsets(canvas, offsets) {
  const { ctx, width, height } = fitCanvas(canvas);
  const ink = getComputedStyle(canvas).color;
  const size = Math.max(10, Math.min(width - MARGIN.left - MARGIN.right, height - MARGIN.top - MARGIN.bottom));
  const reach = Math.max(0.25, ...offsets.flatMap((o) => [Math.abs(o.dx_px), Math.abs(o.dy_px)]));
  const half = 1.15 * reach;
  const x = (dx) => MARGIN.left + ((dx + half) / (2 * half)) * size;
  const y = (dy) => MARGIN.top + ((dy + half) / (2 * half)) * size;
  ctx.clearRect(0, 0, width, height);
  ctx.font = "11px system-ui, sans-serif";
  ctx.lineWidth = 1;
  ctx.strokeStyle = "rgba(128,128,128,0.35)";
  ctx.fillStyle = ink;
  for (const t of ticks(-half, half, 4)) {
    ctx.beginPath(); ctx.moveTo(x(t), MARGIN.top); ctx.lineTo(x(t), MARGIN.top + size); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(MARGIN.left, y(t)); ctx.lineTo(MARGIN.left + size, y(t)); ctx.stroke();
    ctx.textAlign = "center"; ctx.textBaseline = "top";
    ctx.fillText(`${+t.toPrecision(4)}`, x(t), MARGIN.top + size + 3);
    ctx.textAlign = "right"; ctx.textBaseline = "middle";
    ctx.fillText(`${+t.toPrecision(4)}`, MARGIN.left - 4, y(t));
  }
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  ctx.fillText("dx / px", MARGIN.left + size / 2, MARGIN.top + size + 18);
  ctx.save();
  ctx.translate(10, MARGIN.top + size / 2);
  ctx.rotate(-Math.PI / 2);
  ctx.fillText("dy / px (down)", 0, -6);
  ctx.restore();

  ctx.strokeStyle = `rgba(${MARKER_RGB.join(",")},0.35)`;
  ctx.beginPath();
  offsets.forEach((o, i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, x(o.dx_px), y(o.dy_px)));
  ctx.stroke();
  // Labels first: a marker is never hidden under another frame's number.
  ctx.textAlign = "left"; ctx.textBaseline = "bottom";
  ctx.fillStyle = ink;
  for (const o of offsets) ctx.fillText(`${o.frame}`, x(o.dx_px) + MARKER_RADIUS_PX + 1, y(o.dy_px) - 1);
  ctx.fillStyle = `rgb(${MARKER_RGB.join(",")})`;
  for (const o of offsets) {
    ctx.beginPath(); ctx.arc(x(o.dx_px), y(o.dy_px), MARKER_RADIUS_PX, 0, 2 * Math.PI); ctx.fill();
  }
  // Where the plot put 0 px and how many CSS px one offset pixel spans, for whoever checks the drawing.
  canvas.dataset.originCss = `${fmt(x(0), 3)},${fmt(y(0), 3)}`;
  canvas.dataset.cssPerPx = fmt(size / (2 * half), 6);
}
