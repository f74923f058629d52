"use strict";
// A small time-series plot on a <canvas>: bands, lines, points and dashed guides over a shared
// sample axis, with ticks, a grid, a title and axis labels with units. No dependencies.
//
//   const p = new Plot(canvas, {title: "X2", ylabel: "X2 [%]", xlabel: "k"});
//   p.draw(ks, [{type: "band", lo, hi, color}, {type: "line", y, color, label}, ...]);
//
// ks: sample indices (increasing); a line breaks where consecutive ks differ by more than 1
// (events dropped). Each draw records data-points and data-last-k on the canvas.

const Plot = (() => {
  const MARGIN = { left: 62, right: 14, top: 24, bottom: 30 };

  function niceStep(span, n) {
    const raw = span / Math.max(1, n);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const f = raw / mag;
    return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * mag;
  }

  function ticks(lo, hi, n) {
    const step = niceStep(hi - lo, n);
    const values = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) values.push(v);
    return { values, step };
  }

  function label(v, step) {
    const digits = Math.max(0, Math.min(6, -Math.floor(Math.log10(step) + 1e-9)));
    return v.toFixed(digits);
  }

  function extent(layers) {
    let lo = Infinity, hi = -Infinity;
    const see = (v) => { if (Number.isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); } };
    for (const layer of layers) {
      if (layer.type === "hline") see(layer.value);
      for (const key of ["y", "lo", "hi"]) if (layer[key]) layer[key].forEach(see);
    }
    if (!Number.isFinite(lo)) return [0, 1];
    if (hi - lo < 1e-9) return [lo - 1, hi + 1];
    const pad = 0.06 * (hi - lo);
    return [lo - pad, hi + pad];
  }

  class Plot {
    constructor(canvas, opts) {
      this.canvas = canvas;
      this.opts = opts;
    }

    _context() {
      const c = this.canvas, dpr = window.devicePixelRatio || 1;
      const w = c.clientWidth, h = c.clientHeight;
      if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
        c.width = Math.round(w * dpr);
        c.height = Math.round(h * dpr);
      }
      const ctx = c.getContext("2d");
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      ctx.clearRect(0, 0, w, h);
      return { ctx, w, h };
    }

    draw(ks, layers) {
      const { ctx, w, h } = this._context();
      const x0 = MARGIN.left, x1 = w - MARGIN.right, y0 = MARGIN.top, y1 = h - MARGIN.bottom;
      const n = ks.length;
      let kLo = n ? ks[0] : 0, kHi = n ? ks[n - 1] : 1;
      if (kHi - kLo < 1) kHi = kLo + 1;
      const [vLo, vHi] = extent(layers);
      const X = (k) => x0 + (k - kLo) / (kHi - kLo) * (x1 - x0);
      const Y = (v) => y1 - (v - vLo) / (vHi - vLo) * (y1 - y0);

      ctx.font = "11px system-ui, sans-serif";
      ctx.lineWidth = 1;
      // Grid and tick labels.
      ctx.strokeStyle = "#e7eaef";
      ctx.fillStyle = "#6b7585";
      ctx.textAlign = "right";
      ctx.textBaseline = "middle";
      const yt = ticks(vLo, vHi, Math.max(2, Math.floor((y1 - y0) / 32)));
      for (const v of yt.values) {
        ctx.beginPath(); ctx.moveTo(x0, Y(v)); ctx.lineTo(x1, Y(v)); ctx.stroke();
        ctx.fillText(label(v, yt.step), x0 - 6, Y(v));
      }
      ctx.textAlign = "center";
      ctx.textBaseline = "top";
      const xt = ticks(kLo, kHi, Math.max(2, Math.floor((x1 - x0) / 90)));
      for (const k of xt.values) {
        ctx.beginPath(); ctx.moveTo(X(k), y0); ctx.lineTo(X(k), y1); ctx.stroke();
        ctx.fillText(label(k, Math.max(1, xt.step)), X(k), y1 + 4);
      }
      ctx.strokeStyle = "#9aa3b0";
      ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);

      // Data, clipped to the frame.
      ctx.save();
      ctx.beginPath(); ctx.rect(x0, y0, x1 - x0, y1 - y0); ctx.clip();
      for (const layer of layers) this._layer(ctx, layer, ks, X, Y, x0, x1);
      ctx.restore();

      // Title, axis labels, legend.
      ctx.fillStyle = "#1d2430";
      ctx.textAlign = "left";
      ctx.textBaseline = "alphabetic";
      ctx.font = "600 12px system-ui, sans-serif";
      ctx.fillText(this.opts.title, x0, y0 - 8);
      ctx.font = "11px system-ui, sans-serif";
      ctx.fillStyle = "#6b7585";
      ctx.textAlign = "right";
      ctx.fillText(this.opts.xlabel, x1, h - 3);
      ctx.save();
      ctx.translate(13, (y0 + y1) / 2);
      ctx.rotate(-Math.PI / 2);
      ctx.textAlign = "center";
      ctx.fillStyle = "#1d2430";
      ctx.fillText(this.opts.ylabel, 0, 0);
      ctx.restore();
      this._legend(ctx, layers, x1, y0);

      this.canvas.dataset.points = String(n);
      this.canvas.dataset.lastK = n ? String(ks[n - 1]) : "";
    }

    _layer(ctx, layer, ks, X, Y, x0, x1) {
      ctx.setLineDash(layer.dash || []);
      if (layer.type === "hline") {
        ctx.strokeStyle = layer.color;
        ctx.beginPath(); ctx.moveTo(x0, Y(layer.value)); ctx.lineTo(x1, Y(layer.value));
        ctx.stroke();
      } else if (layer.type === "band") {
        ctx.fillStyle = layer.color;
        for (const [a, b] of runs(ks)) {
          ctx.beginPath();
          for (let i = a; i < b; i++) ctx.lineTo(X(ks[i]), Y(layer.hi[i]));
          for (let i = b - 1; i >= a; i--) ctx.lineTo(X(ks[i]), Y(layer.lo[i]));
          ctx.closePath(); ctx.fill();
        }
      } else if (layer.type === "line") {
        ctx.strokeStyle = layer.color;
        ctx.lineWidth = layer.width || 1.5;
        for (const [a, b] of runs(ks)) {
          ctx.beginPath();
          for (let i = a; i < b; i++) {
            // A step line holds each value for its sample (zero-order hold), like the input.
            if (layer.step && i > a) ctx.lineTo(X(ks[i]), Y(layer.y[i - 1]));
            ctx.lineTo(X(ks[i]), Y(layer.y[i]));
          }
          ctx.stroke();
        }
        ctx.lineWidth = 1;
      } else if (layer.type === "points") {
        for (let i = 0; i < ks.length; i++) {
          if (layer.where && !layer.where[i]) continue;
          ctx.fillStyle = layer.color;
          ctx.beginPath(); ctx.arc(X(ks[i]), Y(layer.y[i]), layer.radius || 1.6, 0, 2 * Math.PI);
          ctx.fill();
        }
      }
      ctx.setLineDash([]);
    }

    _legend(ctx, layers, x1, y0) {
      ctx.font = "11px system-ui, sans-serif";
      ctx.textAlign = "right";
      ctx.textBaseline = "alphabetic";
      let x = x1;
      for (const layer of [...layers].reverse()) {
        if (!layer.label) continue;
        ctx.fillStyle = "#1d2430";
        ctx.fillText(layer.label, x, y0 - 8);
        x -= ctx.measureText(layer.label).width + 6;
        ctx.fillStyle = layer.color;
        ctx.strokeStyle = layer.color;
        if (layer.type === "band") ctx.fillRect(x - 14, y0 - 16, 14, 9);
        else if (layer.type === "points") {
          ctx.beginPath(); ctx.arc(x - 7, y0 - 12, 2.5, 0, 2 * Math.PI); ctx.fill();
        } else {
          ctx.setLineDash(layer.dash || []);
          ctx.lineWidth = 2;
          ctx.beginPath(); ctx.moveTo(x - 16, y0 - 12); ctx.lineTo(x, y0 - 12); ctx.stroke();
          ctx.setLineDash([]);
          ctx.lineWidth = 1;
        }
        x -= 26;
      }
    }
  }

  // [start, end) index ranges of consecutive samples.
  function runs(ks) {
    const out = [];
    let a = 0;
    for (let i = 1; i <= ks.length; i++) {
      if (i === ks.length || ks[i] - ks[i - 1] > 1) { if (i > a) out.push([a, i]); a = i; }
    }
    return out;
  }

  return Plot;
})();
