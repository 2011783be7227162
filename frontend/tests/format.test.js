// The page's number formatting (frontend/src/format.js), with Node's own test runner:
// node --test frontend/tests/
import assert from "node:assert/strict";
import test from "node:test";

import * as f from "../src/format.js";

test("a value that rounds to zero is never -0", () => {
  assert.equal(f.um(-0.0004), "0.000");
  assert.equal(f.nm(-0.4), "0");
  assert.equal(f.volts(-0.00001, 3), "0.000");
  assert.equal(f.um(-0.0006), "-0.001");
});

test("unknown numbers are a dash, never a stale or NaN text", () => {
  for (const v of [null, undefined, NaN, Infinity]) assert.equal(f.um(v), "-");
});

test("positions to the nm, errors in whole nm", () => {
  assert.equal(f.um(123.4564), "123.456");
  assert.equal(f.um(0.1 + 0.2), "0.300");
  assert.equal(f.nm(9.6), "10");
});

test("lengths in the unit that reads best, µm not um", () => {
  assert.deepEqual([0.01, 0.1, 1, 10, 100, 1000].map(f.length),
    ["10 nm", "100 nm", "1 µm", "10 µm", "100 µm", "1 mm"]);
});

test("tick labels carry as many decimals as their spacing needs, no float noise", () => {
  assert.deepEqual(f.ticks([0, 0.25, 0.5]), ["0.00", "0.25", "0.50"]);
  assert.deepEqual(f.ticks([0.1, 0.2, 0.30000000000000004]), ["0.1", "0.2", "0.3"]);
  assert.deepEqual(f.ticks([-100, -50, 0, 50]), ["-100", "-50", "0", "50"]);
  assert.deepEqual(f.ticks([149.99, 150, 150.01]), ["149.99", "150.00", "150.01"]);
  assert.deepEqual(f.ticks([-0.0000001, 1]), ["0", "1"]);
});

test("sizes and durations", () => {
  assert.equal(f.size(18_000), "18 kB");
  assert.equal(f.size(200), "1 kB");
  assert.equal(f.size(12_340_000), "12.3 MB");
  assert.equal(f.duration(5.2), "5 s");
  assert.equal(f.duration(125), "2 min");
  assert.equal(f.duration(7500), "2 h 05 min");
});

test("measured values read in the unit that suits them, with their uncertainty", () => {
  assert.equal(f.measured(3.7007214366147108, 0.13819268530523138, "ohm"), "3.701 ± 0.14 Ω");
  assert.equal(f.measured(0.09374365294238357, 0.0044, "H"), "93.74 ± 4.4 mH");
  assert.equal(f.measured(3.2112248738664895e-9, 1.31e-10, "m"), "3.211 ± 0.13 nm");
  assert.equal(f.measured(9.999999999994822e-9, 0, "m"), "10 nm");
  assert.equal(f.measured(0.35, 0, "m/s^2"), "0.35 m/s^2");
  assert.equal(f.measured(0.45, 0, ""), "0.45");
  assert.equal(f.measured(1.52e6, 4.1e4, "N/m"), "1.52 ± 0.041 N/µm");
  assert.equal(f.measured(1.2e-9, 3e-11, "m/V^1.5"), "1.2 ± 0.03 nm/V^1.5");
  assert.equal(f.measured(-0.00001, 0.01, "A"), "-0.00001 ± 0.01 A");
  assert.equal(f.measured(NaN, 1, "kg"), "-");
});
