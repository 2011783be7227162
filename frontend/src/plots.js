// Plots with uPlot (the global from /vendor/uplot): sized to their panel and redrawn when it
// resizes, tall enough to read magnitudes, units on the axes, one time axis for a stack.
import { ticks } from "./format.js";

const MIN_HEIGHT = 120;  // px of canvas: with Y_SPACE, at least 3 y ticks
const Y_SPACE = 20;      // px at least between y ticks

function themeColours() {
  const css = getComputedStyle(document.documentElement);
  return {
    axis: css.getPropertyValue("--plot-axis").trim() || "#444",
    grid: css.getPropertyValue("--plot-grid").trim() || "#0001",
  };
}

/** Records on the element how many y ticks are drawn (data-y-ticks), for tests and for us. */
function yValues(el) {
  return (u, splits) => {
    const labels = ticks(splits);
    el.dataset.yTicks = String(labels.filter((s) => s !== "").length);
    return labels;
  };
}

/** y ticks at a round step (1, 2, 2.5 or 5 x 10^k): the largest step that gives a tick every
 * ~40 px and never fewer than three, so that a magnitude can always be read off. */
function ySplits(u, axisIdx, min, max) {
  const px = u.bbox.height / (window.devicePixelRatio || 1);
  const want = Math.max(3, Math.floor(px / 40));
  const span = max - min;
  if (!(span > 0) || !Number.isFinite(span)) return [min];
  const mag = 10 ** Math.floor(Math.log10(span));
  const steps = [];
  for (const k of [1, 0.1, 0.01]) for (const m of [5, 2.5, 2, 1]) steps.push(m * mag * k);
  const count = (step) => Math.floor(max / step + 1e-9) - Math.ceil(min / step - 1e-9) + 1;
  const step = steps.find((s) => count(s) >= want) || steps[steps.length - 1];
  const out = [];
  for (let v = Math.ceil(min / step - 1e-9) * step; v <= max + step * 1e-9; v += step) {
    out.push(Number(v.toPrecision(12)));
  }
  return out;
}

/**
 * One plot in el: series [{label, stroke, dash}], the y axis labelled with its unit, the x
 * axis in s. opts: {range (y), xRange, sync (cursor key), height, xLabel, showX}: a stack of
 * plots shares one time axis, drawn under the last (showX false on the others).
 */
export function makePlot(el, series, yLabel, opts = {}) {
  const c = themeColours();
  const axis = (label, extra) => ({
    label, stroke: c.axis, grid: { stroke: c.grid, width: 1 }, ticks: { stroke: c.grid, width: 1 },
    ...extra,
  });
  const width = Math.max(el.clientWidth, 200);
  const u = new uPlot({
    width, height: opts.height || MIN_HEIGHT,
    legend: { show: true, live: false },
    cursor: opts.sync ? { sync: { key: opts.sync }, drag: { x: false, y: false } } : { show: false },
    scales: {
      x: { time: false, ...(opts.xRange ? { range: opts.xRange } : {}) },
      y: opts.range ? { range: opts.range } : {},
    },
    axes: [axis(opts.showX === false ? null : opts.xLabel || "t (s)",
      { values: (u_, s) => ticks(s), ...(opts.showX === false ? { size: 6, values: () => [] } : {}) }),
    axis(yLabel, { values: yValues(el), splits: ySplits, size: 64, space: Y_SPACE })],
    series: [{}, ...series],
  }, [[], ...series.map(() => [])], el);
  return u;
}

/** Keeps the plots as wide as their container and at a readable height, as the window changes. */
export function fitToPanel(container, plots, heightOf) {
  const fit = () => {
    for (const p of plots()) {
      const el = p.root.parentElement;
      const w = Math.max(200, Math.floor(el.clientWidth));
      const h = Math.max(MIN_HEIGHT, heightOf(p));
      if (Math.abs(p.width - w) > 1 || Math.abs(p.height - h) > 1) p.setSize({ width: w, height: h });
    }
  };
  // One observer per container: plots rebuilt (a theme change, another run opened) replace it.
  if (container.fitObserver) container.fitObserver.disconnect();
  container.fitObserver = new ResizeObserver(fit);
  container.fitObserver.observe(container);
  return fit;
}
