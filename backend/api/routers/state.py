from __future__ import annotations

from typing import Any

import numpy as np
from fastapi import APIRouter

from backend.api.deps import ServiceDep
from backend.api.schemas import State

router = APIRouter(tags=["state"])


@router.get("/state", response_model=State)
def state(service: ServiceDep) -> dict[str, Any]:
    """The latest 1 kHz sample: mode, position, target, error, drives, fault, stage time."""
    return service.state()


@router.get("/diagnostics")
def diagnostics(service: ServiceDep) -> dict[str, Any]:
    """The control loop's timing: lag of each tick behind its deadline, overruns, ticks; and
    samples the recorder missed (should stay 0)."""
    lags = service.loop.stats.recent()
    stats = service.loop.stats
    if lags.size:
        median, p99, worst = (
            float(np.median(lags)) * 1e3,
            float(np.percentile(lags, 99)) * 1e3,
            float(lags.max()) * 1e3,
        )
    else:
        median = p99 = worst = 0.0
    return {
        "ticks": stats.count,
        "overruns": stats.overruns,
        "lag_median_ms": median,
        "lag_p99_ms": p99,
        "lag_max_ms": worst,
        "lag_window_ticks": int(lags.size),
        "recorder_lost_samples": service.recorder.lost_samples,
        "loop_alive": service.loop.alive,
    }
