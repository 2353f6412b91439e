// Small canvas charts, no library: line plots versus iteration (the paper's Figs. 8 and 9)
// and the centroid's 3D path (Fig. 7). Each chart keeps its data and redraws on the next
// animation frame after a change or a resize; `data-points` on the canvas counts the
// samples drawn (the end-to-end tests read it).

export const COLORS = ["#0072b2", "#d55e00", "#009e73"]; // Okabe–Ito: safe for colour blindness
const INK = "#1d2733";
const GRID = "#d9dee5";
const MUTED = "#5b6775";
const FONT = "12px system-ui, sans-serif";

/** Round tick positions covering [lo, hi]: steps of 1, 2 or 5 × 10^k. */
export function niceTicks(lo, hi, target = 5) {
  if (!(hi > lo)) {
    const pad = Math.abs(lo) > 0 ? Math.abs(lo) * 0.1 : 1;
    return niceTicks(lo - pad, hi + pad, target);
  }
  const raw = (hi - lo) / target;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw);
  const ticks = [];
  for (let v = Math.floor(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    ticks.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  if (ticks[0] > lo) ticks.unshift(ticks[0] - step);
  if (ticks[ticks.length - 1] < hi) ticks.push(ticks[ticks.length - 1] + step);
  return { ticks, step };
}

function label(v, step) {
  const digits = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  return v.toFixed(Math.min(digits, 6));
}

/** Base class: a canvas that follows its container's width at the device's pixel ratio. */
class CanvasChart {
  constructor(parent, { height, ariaLabel }) {
    this.canvas = document.createElement("canvas");
    this.canvas.className = "chart";
    this.canvas.setAttribute("role", "img");
    this.canvas.setAttribute("aria-label", ariaLabel);
    this.canvas.dataset.points = "0";
    this.height = height;
    parent.append(this.canvas);
    this.pending = false;
    this.observer = new ResizeObserver(() => this.redraw());
    this.observer.observe(this.canvas);
  }

  redraw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      const width = this.canvas.clientWidth;
      if (!width) return;
      const ratio = window.devicePixelRatio || 1;
      this.canvas.width = Math.round(width * ratio);
      this.canvas.height = Math.round(this.height * ratio);
      const ctx = this.canvas.getContext("2d");
      ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
      ctx.clearRect(0, 0, width, this.height);
      ctx.font = FONT;
      this.paint(ctx, width, this.height);
    });
  }

  dispose() {
    this.observer.disconnect();
  }
}

/**
 * Series against iteration. `unit(maxAbs)` returns [unit, scale] for the data's magnitude
 * (e.g. µm below 1 mm); `band` a tolerance ±band (in data units) shaded around zero.
 */
export class LineChart extends CanvasChart {
  constructor(parent, { title, series, unit, band = null, height = 150 }) {
    super(parent, { height, ariaLabel: title });
    this.title = title;
    this.series = series; // [{label, color}]
    this.unit = typeof unit === "function" ? unit : () => [unit, 1];
    this.band = band;
    this.clear();
  }

  clear() {
    this.xs = [];
    this.ys = this.series.map(() => []);
    this.canvas.dataset.points = "0";
    this.redraw();
  }

  /** Append one sample: x and one value per series. */
  push(x, values) {
    this.xs.push(x);
    values.forEach((v, i) => this.ys[i].push(v));
    this.canvas.dataset.points = String(this.xs.length);
    this.canvas.dataset.lastX = String(x); // the iteration it ends at (tests: one numbering)
    this.redraw();
  }

  paint(ctx, width, height) {
    const all = this.ys.flat().filter(Number.isFinite);
    const maxAbs = all.reduce((m, v) => Math.max(m, Math.abs(v)), 0);
    const [unit, scale] = this.unit(maxAbs);
    this.canvas.dataset.unit = unit; // what the axis reads in (tests, assistive tools)
    const pad = { left: 58, right: 10, top: 22, bottom: 26 };
    const w = width - pad.left - pad.right;
    const h = height - pad.top - pad.bottom;
    ctx.fillStyle = INK;
    ctx.textBaseline = "alphabetic";
    ctx.textAlign = "left";
    ctx.fillText(`${this.title} (${unit}) vs iteration`, pad.left, 14);
    this.legend(ctx, width - pad.right);
    if (!this.xs.length) {
      ctx.fillStyle = MUTED;
      ctx.fillText("no data yet", pad.left + 8, pad.top + h / 2);
      return;
    }
    let lo = Math.min(0, ...all) * scale;
    let hi = Math.max(0, ...all) * scale;
    if (this.band !== null && maxAbs < this.band * 4) {
      lo = Math.min(lo, -this.band * scale);
      hi = Math.max(hi, this.band * scale);
    }
    const yt = niceTicks(lo, hi, 4);
    const [y0, y1] = [yt.ticks[0], yt.ticks[yt.ticks.length - 1]];
    const xMax = Math.max(1, this.xs[this.xs.length - 1]);
    const xt = niceTicks(0, xMax, Math.max(2, Math.floor(w / 70)));
    const x1 = xt.ticks[xt.ticks.length - 1];
    const X = (x) => pad.left + (x / x1) * w;
    const Y = (y) => pad.top + h - ((y - y0) / (y1 - y0)) * h;
    if (this.band !== null) {
      ctx.fillStyle = "rgba(0, 158, 115, 0.12)";
      const top = Y(Math.min(y1, this.band * scale));
      ctx.fillRect(pad.left, top, w, Y(Math.max(y0, -this.band * scale)) - top);
    }
    ctx.strokeStyle = GRID;
    ctx.lineWidth = 1;
    ctx.fillStyle = MUTED;
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const t of yt.ticks) {
      ctx.beginPath();
      ctx.moveTo(pad.left, Y(t));
      ctx.lineTo(pad.left + w, Y(t));
      ctx.stroke();
      ctx.fillText(label(t, yt.step), pad.left - 6, Y(t));
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const t of xt.ticks) ctx.fillText(label(t, xt.step), X(t), pad.top + h + 6);
    ctx.strokeStyle = INK;
    ctx.beginPath();
    ctx.moveTo(pad.left, Y(0));
    ctx.lineTo(pad.left + w, Y(0));
    ctx.stroke();
    this.ys.forEach((ys, i) => {
      ctx.strokeStyle = this.series[i].color;
      ctx.lineWidth = 1.8;
      ctx.beginPath();
      let started = false;
      ys.forEach((v, k) => {
        if (!Number.isFinite(v)) return;
        const [px, py] = [X(this.xs[k]), Y(v * scale)];
        if (started) ctx.lineTo(px, py);
        else ctx.moveTo(px, py);
        started = true;
      });
      ctx.stroke();
    });
  }

  legend(ctx, right) {
    if (this.series.length < 2) return;
    ctx.textAlign = "right";
    let x = right;
    for (let i = this.series.length - 1; i >= 0; i--) {
      const s = this.series[i];
      ctx.fillStyle = INK;
      ctx.fillText(s.label, x, 14);
      x -= ctx.measureText(s.label).width + 4;
      ctx.fillStyle = s.color;
      ctx.fillRect(x - 14, 8, 14, 4);
      x -= 26;
    }
    ctx.textAlign = "left";
  }
}

/**
 * A 3D polyline (the centroid's path, mm, oct frame: z points down into the sample) in an
 * orthographic view that the user turns by dragging; its box is drawn with its extents.
 */
export class PathChart extends CanvasChart {
  constructor(parent, { title, height = 300 }) {
    super(parent, { height, ariaLabel: title });
    this.title = title;
    this.yaw = -0.6;
    this.pitch = 0.45;
    this.canvas.classList.add("draggable");
    this.canvas.addEventListener("pointerdown", (e) => this.drag(e));
    this.clear();
  }

  clear() {
    this.points = [];
    this.target = null;
    this.canvas.dataset.points = "0";
    this.redraw();
  }

  /** Where the path should end (the reference centroid). */
  setTarget(p) {
    this.target = p;
    this.redraw();
  }

  push(p) {
    this.points.push(p);
    this.canvas.dataset.points = String(this.points.length);
    this.redraw();
  }

  drag(down) {
    this.canvas.setPointerCapture(down.pointerId);
    const [yaw, pitch, x0, y0] = [this.yaw, this.pitch, down.clientX, down.clientY];
    const move = (e) => {
      this.yaw = yaw + (e.clientX - x0) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - y0) * 0.01));
      this.redraw();
    };
    const up = () => {
      this.canvas.removeEventListener("pointermove", move);
      this.canvas.removeEventListener("pointerup", up);
    };
    this.canvas.addEventListener("pointermove", move);
    this.canvas.addEventListener("pointerup", up);
  }

  /** Screen coordinates (right, up) of an oct-frame point; z down, so "up" is -z. */
  view(p, centre) {
    const [x, y, z] = [p[0] - centre[0], p[1] - centre[1], -(p[2] - centre[2])];
    const [cy, sy, cp, sp] = [Math.cos(this.yaw), Math.sin(this.yaw),
      Math.cos(this.pitch), Math.sin(this.pitch)];
    const xr = cy * x - sy * y;
    const yr = sy * x + cy * y;
    return [xr, cp * z + sp * yr];
  }

  paint(ctx, width, height) {
    ctx.fillStyle = INK;
    ctx.textAlign = "left";
    ctx.fillText(`${this.title} (mm, oct frame; drag to turn)`, 8, 14);
    const pts = this.target ? [...this.points, this.target] : this.points;
    if (!pts.length) {
      ctx.fillStyle = MUTED;
      ctx.fillText("no data yet", 16, height / 2);
      return;
    }
    const lo = [0, 1, 2].map((i) => Math.min(...pts.map((p) => p[i])));
    const hi = [0, 1, 2].map((i) => Math.max(...pts.map((p) => p[i])));
    const span = Math.max(1e-3, ...hi.map((v, i) => v - lo[i]));
    lo.forEach((v, i) => { // an equal-aspect box, at least a tenth of the largest span
      const pad = Math.max(0, span * 0.1 - (hi[i] - v)) / 2;
      lo[i] -= pad;
      hi[i] += pad;
    });
    const centre = lo.map((v, i) => (v + hi[i]) / 2);
    const corners = [];
    for (const x of [lo[0], hi[0]]) for (const y of [lo[1], hi[1]]) for (const z of [lo[2], hi[2]]) {
      corners.push([x, y, z]);
    }
    const flat = corners.map((c) => this.view(c, centre));
    const ext = Math.max(...flat.map(([u, v]) => Math.max(Math.abs(u), Math.abs(v))), 1e-6);
    const s = (Math.min(width, height - 30) / 2 - 24) / ext;
    const S = (p) => {
      const [u, v] = this.view(p, centre);
      return [width / 2 + u * s, 16 + (height - 16) / 2 - v * s];
    };
    ctx.strokeStyle = GRID;
    ctx.lineWidth = 1;
    for (let i = 0; i < 8; i++) for (let j = i + 1; j < 8; j++) {
      const d = [0, 1, 2].filter((k) => corners[i][k] !== corners[j][k]).length;
      if (d !== 1) continue;
      const [a, b] = [S(corners[i]), S(corners[j])];
      ctx.beginPath();
      ctx.moveTo(...a);
      ctx.lineTo(...b);
      ctx.stroke();
    }
    // The box's three edges from its first corner, named with their axis and extent.
    ctx.fillStyle = MUTED;
    ["x", "y", "z"].forEach((name, k) => {
      const end = [...lo];
      end[k] = hi[k];
      const [a, b] = [S(lo), S(end)];
      ctx.strokeStyle = COLORS[k];
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(...a);
      ctx.lineTo(...b);
      ctx.stroke();
      ctx.fillStyle = COLORS[k];
      ctx.fillText(`${name} ${lo[k].toFixed(2)}…${hi[k].toFixed(2)}`, b[0] + 4, b[1] - 4);
    });
    ctx.strokeStyle = INK;
    ctx.lineWidth = 1.8;
    ctx.beginPath();
    this.points.forEach((p, i) => (i ? ctx.lineTo(...S(p)) : ctx.moveTo(...S(p))));
    ctx.stroke();
    const dot = (p, r, fill) => {
      ctx.fillStyle = fill;
      ctx.beginPath();
      ctx.arc(...S(p), r, 0, 2 * Math.PI);
      ctx.fill();
    };
    this.points.forEach((p) => dot(p, 2, INK));
    if (this.points.length) {
      dot(this.points[0], 5, COLORS[1]);
      dot(this.points[this.points.length - 1], 5, COLORS[0]);
    }
    if (this.target) {
      const [tx, ty] = S(this.target);
      ctx.strokeStyle = COLORS[2];
      ctx.lineWidth = 2.5;
      ctx.beginPath();
      ctx.moveTo(tx - 7, ty - 7);
      ctx.lineTo(tx + 7, ty + 7);
      ctx.moveTo(tx - 7, ty + 7);
      ctx.lineTo(tx + 7, ty - 7);
      ctx.stroke();
    }
    this.key(ctx, height);
  }

  key(ctx, height) {
    const items = [[COLORS[1], "start"], [COLORS[0], "now"], [COLORS[2], "reference (×)"]];
    let x = 8;
    for (const [color, text] of items) {
      ctx.fillStyle = color;
      ctx.fillRect(x, height - 14, 10, 10);
      ctx.fillStyle = INK;
      ctx.fillText(text, x + 14, height - 5);
      x += ctx.measureText(text).width + 32;
    }
  }
}
