"""Scan the stage from Bluesky over EPICS: `piezo-console ioc --prefix LAB:PZ: --console URL`
serves the motor record LAB:PZ:x; this is what a beamline script does with it (5 points 10 nm
apart, plotted, the plot saved beside). Usage: python examples/bluesky_scan.py [PREFIX] [PNG]"""

import sys

import matplotlib

matplotlib.use("Agg")
import bluesky.plans as bp
from bluesky import RunEngine
from bluesky.callbacks import LivePlot
from ophyd import EpicsMotor, set_cl
from ophyd.sim import det

set_cl("caproto")  # pure-Python Channel Access: no libca needed
prefix, png = (sys.argv[1:] + ["LAB:PZ:", "bluesky_scan.png"][len(sys.argv) - 1 :])[:2]
motor = EpicsMotor(f"{prefix}x", name="x")
motor.wait_for_connection(timeout=10)
plot = LivePlot("x", "x", marker="o")  # the readback against the point number
RE = RunEngine({})
RE(bp.scan([det], motor, 100.0, 100.04, 5), plot)
plot.ax.set_xlabel("point")
plot.ax.set_ylabel("x readback (um)")
plot.ax.figure.savefig(png)
print(f"scanned {prefix}x 100.00 to 100.04 um in 5 points: {png}")
