"""The console on EPICS Channel Access: one motor record per axis, served by caproto, as a
client of the console's API (see backend.ioc.server)."""

import os

# caproto batches monitor updates for up to this long when they come fast (its default 10 ms):
# the last .RBV of a move must reach the clients before its put completes (see
# AxisRecord.finish), so batches are kept short. Read when caproto's server is imported.
os.environ.setdefault("CAPROTO_SERVER_HIGH_LOAD_TIMEOUT_SEC", "0.002")
