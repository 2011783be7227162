// Every number the page shows is formatted here, once: fixed decimals per quantity, never "-0",
// never float noise, "-" for what is not known (null, NaN, a lost link).

export const DASH = "-";

/** v with d decimals; "-" when unknown; a value that rounds to zero is "0.000", not "-0.000". */
export function fixed(v, d) {
  if (v == null || !Number.isFinite(v)) return DASH;
  const text = v.toFixed(d);
  return Number(text) === 0 ? (0).toFixed(d) : text;
}

export const um = (v) => fixed(v, 3);          // a position in µm, to the nm
export const nm = (v) => fixed(v, 0);          // an error in nm
export const volts = (v, d = 3) => fixed(v, d);
export const seconds = (v) => fixed(v, 3);

/** A step or a span of length in the unit that reads best: 10 nm, 1 µm, 1 mm. */
export function length(um_) {
  if (um_ < 1) return `${Math.round(um_ * 1000)} nm`;
  if (um_ >= 1000) return `${Number((um_ / 1000).toPrecision(6))} mm`;
  return `${Number(um_.toPrecision(6))} µm`;
}

/** Bytes as kB or MB. */
export function size(bytes) {
  if (bytes == null) return DASH;
  const mb = bytes / 1e6;
  return mb < 1 ? `${Math.max(1, Math.round(mb * 1000))} kB` : `${mb.toFixed(1)} MB`;
}

/** Wall-clock time (s since the epoch) as local HH:MM:SS. */
export function clock(wall) {
  if (wall == null) return DASH;
  return new Date(wall * 1000).toLocaleTimeString([], { hour12: false });
}

/** Wall-clock date and time, for lists that span days. */
export function stamp(wall) {
  if (wall == null) return DASH;
  const d = new Date(wall * 1000);
  const pad = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ` +
    `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
}

/** A duration in s as "12 s", "5 min", "2 h 05 min". */
export function duration(s) {
  if (s == null || !Number.isFinite(s)) return DASH;
  if (s < 60) return `${Math.floor(s)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min`;
  const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60);
  return `${h} h ${String(m).padStart(2, "0")} min`;
}

/** Tick labels of a plot axis: as many decimals as the spacing of the ticks needs (0.25 V
 * apart: 2; 50 nm apart: 0). */
export function ticks(splits) {
  const finite = splits.filter((v) => v != null && Number.isFinite(v));
  let step = Infinity;
  for (let i = 1; i < finite.length; i++) step = Math.min(step, Math.abs(finite[i] - finite[i - 1]));
  let d = 0;
  if (Number.isFinite(step) && step > 0) {
    while (d < 6 && Math.abs(Math.round(step * 10 ** d) - step * 10 ** d) > 1e-6 * 10 ** d) d += 1;
  }
  return splits.map((v) => (v == null ? "" : fixed(v, d)));
}

// A measured value's unit as the page shows it, and the factor from the SI unit it comes in.
const SHOWN = { H: ["mH", 1e3], "N/m": ["N/µm", 1e-6], "m/V^1.5": ["nm/V^1.5", 1e9], ohm: ["Ω", 1] };

/** A measured value with its uncertainty, "3.701 ± 0.14 Ω": four significant digits, two of the
 * uncertainty (none shown when it is 0: a value known exactly, or a chosen gain), lengths in nm
 * or µm, inductance in mH, stiffness in N/µm. */
export function measured(value, uncertainty, unit) {
  if (value == null || !Number.isFinite(value)) return DASH;
  let [shown, k] = SHOWN[unit] || [unit, 1];
  if (unit === "m") [shown, k] = Math.abs(value) < 1e-6 ? ["nm", 1e9] : ["µm", 1e6];
  const v = value * k, u = Math.abs((uncertainty ?? 0) * k);
  const text = (x, p) => { const t = String(Number(x.toPrecision(p))); return Number(t) === 0 ? "0" : t; };
  const shownUnit = shown ? ` ${shown}` : "";
  if (!(u > 0) || !Number.isFinite(u)) return `${text(v, 4)}${shownUnit}`;  // exact, or a choice
  return `${text(v, 4)} ± ${text(u, 2)}${shownUnit}`;
}
