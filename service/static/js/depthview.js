// The height map in false colour with its colour bar, µm rulers along two edges and a scale bar, the height (and
// its uncertainty, where the job has one) under the cursor, and the line-profile tool: draw a line on the map, see
// the heights along it, pick two levels on the plot, read the step between them.

import { INVALID_RGB, drawColourBar, drawRuler, finiteSorted, fitCanvas, fmt, median, percentile, roundDown125, tickLabel,
  ticks, viridis } from "./plot.js";

// Heights along the segment p0-p1 (continuous pixel coordinates, pixel (i, j) covers i..i+1), one sample per
// pixel of length: each sample is the height of the pixel it falls in (no interpolation across a step edge).
export function sampleLine(depth, p0, p1, pxUm) {
  const length = Math.hypot(p1.x - p0.x, p1.y - p0.y);
  const n = Math.max(2, Math.ceil(length) + 1);
  const distanceUm = new Float64Array(n);
  const heightUm = new Float64Array(n);
  for (let i = 0; i < n; i++) {
    const t = i / (n - 1);
    const col = Math.min(depth.width - 1, Math.max(0, Math.floor(p0.x + t * (p1.x - p0.x))));
    const row = Math.min(depth.height - 1, Math.max(0, Math.floor(p0.y + t * (p1.y - p0.y))));
    distanceUm[i] = t * length * pxUm;
    heightUm[i] = depth.data[row * depth.width + col];
  }
  return { distanceUm, heightUm };
}

// Median height of the profile samples between two distances; NaN where no valid sample lies there.
export function levelOf(profile, fromUm, toUm) {
  const lo = Math.min(fromUm, toUm);
  const hi = Math.max(fromUm, toUm);
  const picked = [];
  profile.distanceUm.forEach((d, i) => { if (d >= lo && d <= hi) picked.push(profile.heightUm[i]); });
  const valid = picked.filter(Number.isFinite);
  return { lo, hi, heightUm: median(valid), count: valid.length };
}

const PLOT = { left: 52, right: 12, top: 10, bottom: 34 };
const LEVEL_COLOURS = { A: "#d9480f", B: "#1971c2" };
const SCALE_BAR_SHARE = 0.25; // the scale bar is the longest round length up to this share of the map's width
const SCALE_BAR_MARGIN_CSS = 10;

export class DepthView {
  // originUm: the lateral position of pixel (0, 0) on the part (a light-field map's object grid), µm.
  // uncertainty: uncertainty.tiff as read (1σ, µm, NaN where invalid) or null where the job has none.
  constructor(root, depth, pxUm, originUm = [0, 0], uncertainty = null) {
    this.depth = depth;
    this.uncertainty = uncertainty;
    this.pxUm = pxUm;
    this.originUm = originUm;
    this.map = root.querySelector("#depth-canvas");
    this.overlay = root.querySelector("#depth-overlay");
    this.bar = root.querySelector("#colour-bar");
    this.area = root.querySelector(".depth-area");
    this.xRuler = root.querySelector("#depth-xaxis");
    this.yRuler = root.querySelector("#depth-yaxis");
    this.readout = root.querySelector("#cursor-readout");
    this.plot = root.querySelector("#profile-plot");
    this.profileReadout = root.querySelector("#profile-readout");
    this.stepReadout = root.querySelector("#step-readout");
    this.stepSave = root.querySelector("#step-save");
    const sorted = finiteSorted(depth.data);
    this.lo = percentile(sorted, 1);
    this.hi = percentile(sorted, 99);
    if (!(this.hi > this.lo)) { this.lo -= 0.5; this.hi += 0.5; }
    this.line = null;
    this.profile = null;
    this.levels = {};
    this.nextLevel = "A";
    // Every listener goes with this view: the next result's view binds the same canvases afresh.
    this.listeners = new AbortController();
    this.drawMap();
    this.bindMap();
    this.bindPlot();
    this.on(window, "resize", () => this.redraw());
    this.redraw();
  }

  on(target, type, handler) {
    target.addEventListener(type, handler, { signal: this.listeners.signal });
  }

  destroy() {
    this.listeners.abort();
  }

  // The largest size with the map's aspect ratio that fits the card's width (less the y ruler) and most of the
  // screen's height; the rulers take the map's length.
  layout() {
    const area = this.area.getBoundingClientRect();
    const room = area.width - this.yRuler.getBoundingClientRect().width;
    const scale = Math.min(room / this.depth.width, (0.52 * window.innerHeight) / this.depth.height);
    const [w, h] = [Math.floor(this.depth.width * scale), Math.floor(this.depth.height * scale)];
    this.map.style.width = `${w}px`;
    this.map.style.height = `${h}px`;
    this.xRuler.style.width = `${w}px`;
    this.yRuler.style.height = `${h}px`;
    return { w, h };
  }

  redraw() {
    const { w, h } = this.layout();
    const [x0, y0] = this.originUm;
    drawRuler(this.xRuler, { originUm: x0, spanUm: this.depth.width * this.pxUm, lengthCss: w, side: "bottom",
      title: "x / µm" });
    drawRuler(this.yRuler, { originUm: y0, spanUm: this.depth.height * this.pxUm, lengthCss: h, side: "left",
      title: "y / µm" });
    drawColourBar(this.bar, this.lo, this.hi);
    this.drawOverlay();
    this.drawProfile();
  }

  colour(z) {
    return Number.isFinite(z) ? viridis((z - this.lo) / (this.hi - this.lo)) : INVALID_RGB;
  }

  drawMap() {
    const { width, height, data } = this.depth;
    this.map.width = width;
    this.map.height = height;
    const ctx = this.map.getContext("2d");
    const image = ctx.createImageData(width, height);
    for (let i = 0; i < data.length; i++) {
      const [r, g, b] = this.colour(data[i]);
      image.data.set([r, g, b, 255], 4 * i);
    }
    ctx.putImageData(image, 0, 0);
  }

  pixelAt(event) {
    const rect = this.map.getBoundingClientRect();
    return {
      x: ((event.clientX - rect.left) / rect.width) * this.depth.width,
      y: ((event.clientY - rect.top) / rect.height) * this.depth.height,
    };
  }

  showHeight(p) {
    const col = Math.floor(p.x);
    const row = Math.floor(p.y);
    if (col < 0 || row < 0 || col >= this.depth.width || row >= this.depth.height) return;
    const z = this.depth.data[row * this.depth.width + col];
    const [x0, y0] = this.originUm;
    const where = `x ${col} px, y ${row} px (${fmt(x0 + col * this.pxUm, 1)}, ${fmt(y0 + row * this.pxUm, 1)} µm)`;
    const sigma = this.uncertainty ? this.uncertainty.data[row * this.depth.width + col] : NaN;
    const height = !Number.isFinite(z) ? "no valid height"
      : Number.isFinite(sigma) ? `z ${fmt(z)} ± ${fmt(sigma)} µm` : `z ${fmt(z)} µm`;
    this.readout.textContent = `${where}: ${height}`;
  }

  bindMap() {
    let drawing = false;
    this.on(this.overlay, "pointerdown", (e) => {
      drawing = true;
      this.overlay.setPointerCapture(e.pointerId);
      const p = this.pixelAt(e);
      this.line = { p0: p, p1: p };
      this.showHeight(p);
      this.drawOverlay();
    });
    this.on(this.overlay, "pointermove", (e) => {
      const p = this.pixelAt(e);
      this.showHeight(p);
      if (drawing) { this.line.p1 = p; this.drawOverlay(); }
    });
    const finish = (e) => {
      if (!drawing) return;
      drawing = false;
      this.line.p1 = this.pixelAt(e);
      this.setLine(this.line.p0, this.line.p1);
    };
    this.on(this.overlay, "pointerup", finish);
    this.on(this.overlay, "pointercancel", finish);
  }

  setLine(p0, p1) {
    this.line = { p0, p1 };
    this.levels = {};
    this.nextLevel = "A";
    if (Math.hypot(p1.x - p0.x, p1.y - p0.y) < 2) {
      this.profile = null;
      this.profileReadout.textContent = "Drag across the map to draw a profile line.";
    } else {
      this.profile = sampleLine(this.depth, p0, p1, this.pxUm);
      const f = (p) => `(${Math.floor(p.x)}, ${Math.floor(p.y)})`;
      this.profileReadout.textContent = `Profile ${f(p0)} → ${f(p1)} px, ${fmt(this.profile.distanceUm.at(-1), 1)} µm long. ` +
        "Drag on the plot to pick level A, then level B.";
    }
    this.showStep();
    this.drawOverlay();
    this.drawProfile();
  }

  // A white bar with a dark edge (readable on every colour of the map) in the lower left corner, a round length.
  drawScaleBar(ctx, width, height) {
    const cssPerUm = width / (this.depth.width * this.pxUm);
    const um = roundDown125((SCALE_BAR_SHARE * width) / cssPerUm);
    const length = um * cssPerUm;
    const y = height - SCALE_BAR_MARGIN_CSS;
    ctx.save();
    ctx.fillStyle = "#000";
    ctx.fillRect(SCALE_BAR_MARGIN_CSS - 1, y - 5, length + 2, 7);
    ctx.fillStyle = "#fff";
    ctx.fillRect(SCALE_BAR_MARGIN_CSS, y - 4, length, 5);
    ctx.font = "bold 12px system-ui, sans-serif";
    ctx.textBaseline = "bottom";
    ctx.lineWidth = 3;
    ctx.strokeStyle = "#000";
    ctx.strokeText(`${tickLabel(um)} µm`, SCALE_BAR_MARGIN_CSS, y - 7);
    ctx.fillText(`${tickLabel(um)} µm`, SCALE_BAR_MARGIN_CSS, y - 7);
    ctx.restore();
    this.overlay.dataset.scaleBarUm = tickLabel(um);
    this.overlay.dataset.scaleBarCss = fmt(length, 2);
  }

  drawOverlay() {
    const { ctx, width, height } = fitCanvas(this.overlay);
    ctx.clearRect(0, 0, width, height);
    this.drawScaleBar(ctx, width, height);
    if (!this.line) return;
    const sx = width / this.depth.width;
    const sy = height / this.depth.height;
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#fff";
    ctx.shadowColor = "#000";
    ctx.shadowBlur = 3;
    ctx.beginPath();
    ctx.moveTo(this.line.p0.x * sx, this.line.p0.y * sy);
    ctx.lineTo(this.line.p1.x * sx, this.line.p1.y * sy);
    ctx.stroke();
    for (const [name, level] of Object.entries(this.levels)) {
      // Mark each picked stretch on the map line too, so the operator sees where the levels lie.
      const total = this.profile.distanceUm.at(-1);
      const at = (d) => ({ x: this.line.p0.x + (d / total) * (this.line.p1.x - this.line.p0.x),
        y: this.line.p0.y + (d / total) * (this.line.p1.y - this.line.p0.y) });
      const a = at(level.lo);
      const b = at(level.hi);
      ctx.strokeStyle = LEVEL_COLOURS[name];
      ctx.lineWidth = 5;
      ctx.beginPath();
      ctx.moveTo(a.x * sx, a.y * sy);
      ctx.lineTo(b.x * sx, b.y * sy);
      ctx.stroke();
    }
  }

  plotFrame() {
    const { ctx, width, height } = fitCanvas(this.plot);
    const d = this.profile.distanceUm;
    const h = finiteSorted(this.profile.heightUm);
    let zlo = h.length ? h[0] : 0;
    let zhi = h.length ? h[h.length - 1] : 1;
    const pad = Math.max(0.05 * (zhi - zlo), 0.5);
    zlo -= pad;
    zhi += pad;
    const x = (v) => PLOT.left + (v / d.at(-1)) * (width - PLOT.left - PLOT.right);
    const y = (v) => height - PLOT.bottom - ((v - zlo) / (zhi - zlo)) * (height - PLOT.top - PLOT.bottom);
    const toDistance = (px) => ((px - PLOT.left) / (width - PLOT.left - PLOT.right)) * d.at(-1);
    return { ctx, width, height, x, y, zlo, zhi, toDistance };
  }

  drawProfile() {
    if (!this.profile) {
      const { ctx, width, height } = fitCanvas(this.plot);
      ctx.clearRect(0, 0, width, height);
      return;
    }
    const f = this.plotFrame();
    const { ctx, width, height, x, y } = f;
    const ink = getComputedStyle(this.plot).color;
    ctx.clearRect(0, 0, width, height);
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillStyle = ink;
    ctx.strokeStyle = "rgba(128,128,128,0.35)";
    ctx.lineWidth = 1;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const t of ticks(f.zlo, f.zhi, 5)) {
      ctx.beginPath(); ctx.moveTo(PLOT.left, y(t)); ctx.lineTo(width - PLOT.right, y(t)); ctx.stroke();
      ctx.fillText(tickLabel(t), PLOT.left - 4, y(t));
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const total = this.profile.distanceUm.at(-1);
    for (const t of ticks(0, total, 6)) ctx.fillText(tickLabel(t), x(t), height - PLOT.bottom + 4);
    ctx.fillText("distance along the line / µm", (PLOT.left + width) / 2, height - 14);
    ctx.save();
    ctx.translate(12, (height - PLOT.bottom) / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.fillText("height / µm", 0, -6);
    ctx.restore();
    for (const [name, level] of Object.entries(this.levels)) {
      ctx.fillStyle = LEVEL_COLOURS[name] + "33";
      ctx.fillRect(x(level.lo), PLOT.top, Math.max(1, x(level.hi) - x(level.lo)), height - PLOT.top - PLOT.bottom);
      if (Number.isFinite(level.heightUm)) {
        ctx.strokeStyle = LEVEL_COLOURS[name];
        ctx.setLineDash([5, 4]);
        ctx.beginPath(); ctx.moveTo(PLOT.left, y(level.heightUm)); ctx.lineTo(width - PLOT.right, y(level.heightUm)); ctx.stroke();
        ctx.setLineDash([]);
        ctx.fillStyle = LEVEL_COLOURS[name];
        ctx.textAlign = "left";
        ctx.fillText(name, x(level.lo) + 3, PLOT.top + 2);
      }
    }
    ctx.strokeStyle = ink;
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    let pen = false;
    this.profile.distanceUm.forEach((dist, i) => {
      const z = this.profile.heightUm[i];
      if (!Number.isFinite(z)) { pen = false; return; }
      if (pen) ctx.lineTo(x(dist), y(z)); else ctx.moveTo(x(dist), y(z));
      pen = true;
    });
    ctx.stroke();
  }

  bindPlot() {
    let start = null;
    const distanceAt = (e) => {
      const rect = this.plot.getBoundingClientRect();
      const total = this.profile.distanceUm.at(-1);
      return Math.min(total, Math.max(0, this.plotFrame().toDistance(e.clientX - rect.left)));
    };
    this.on(this.plot, "pointerdown", (e) => {
      if (!this.profile) return;
      this.plot.setPointerCapture(e.pointerId);
      start = distanceAt(e);
    });
    this.on(this.plot, "pointermove", (e) => {
      if (start === null) return;
      this.levels[this.nextLevel] = levelOf(this.profile, start, distanceAt(e));
      this.drawProfile();
    });
    const finish = (e) => {
      if (start === null) return;
      this.levels[this.nextLevel] = levelOf(this.profile, start, distanceAt(e));
      start = null;
      this.nextLevel = this.nextLevel === "A" ? "B" : "A";
      this.showStep();
      this.drawOverlay();
      this.drawProfile();
    };
    this.on(this.plot, "pointerup", finish);
    this.on(this.plot, "pointercancel", finish);
  }

  showStep() {
    const parts = ["A", "B"].filter((n) => this.levels[n]).map((n) => {
      const l = this.levels[n];
      return `level ${n} ${fmt(l.heightUm)} µm (median of ${l.count} points, ${fmt(l.lo, 1)}–${fmt(l.hi, 1)} µm)`;
    });
    const { A, B } = this.levels;
    const step = A && B ? B.heightUm - A.heightUm : NaN;
    this.stepReadout.textContent = (A && B ? `Step height B − A: ${fmt(step)} µm. ` : "") + parts.join("; ");
    if (this.stepSave) this.stepSave.disabled = !(A && B);
  }

  // Levels A and B as the evaluation's regions: strips of 2 halfWidthPx across the line, in the map's pixels
  // (a region's pixel centre lies at its index; the map's pixel col covers col..col + 1 here). null until both
  // levels are picked.
  stepRegions(halfWidthPx = 1.5) {
    const { A, B } = this.levels;
    if (!this.line || !this.profile || !A || !B) return null;
    const { p0, p1 } = this.line;
    const dx = p1.x - p0.x;
    const dy = p1.y - p0.y;
    const length = Math.hypot(dx, dy);
    const totalUm = this.profile.distanceUm.at(-1);
    const [nx, ny] = [(-dy / length) * halfWidthPx, (dx / length) * halfWidthPx];
    const at = (d) => [p0.x - 0.5 + (d / totalUm) * dx, p0.y - 0.5 + (d / totalUm) * dy];
    const strip = (level) => {
      const [[ax, ay], [bx, by]] = [at(level.lo), at(level.hi)];
      return { shape: "polygon", unit: "px",
        points: [[ax + nx, ay + ny], [bx + nx, by + ny], [bx - nx, by - ny], [ax - nx, ay - ny]] };
    };
    return { reference: strip(A), measure: strip(B) };
  }
}
