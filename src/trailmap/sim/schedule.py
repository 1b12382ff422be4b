"""The simulated clock: when each message is stamped and when it is logged.

Stamps (header.stamp) are sensor time from ``START_NS``; log times add each driver's latency.
"""

from __future__ import annotations

import numpy as np

from trailmap.sim.config import SimConfig

START_NS = 1_700_000_000_000_000_000  # sim clock origin (2023-11-14), like a real bag's epoch
LIDAR_LATENCY_NS = 5_000_000  # after the end of the turn
CAMERA_LATENCY_NS = 40_000_000
ODOM_LATENCY_NS = 15_000_000


def message_schedule(duration_s: float, cfg: SimConfig) -> list[tuple[int, int, str, int]]:
    """(log time, order, kind, stamp) of every message, in log-time order."""
    events = [(START_NS, 0, "tf_static", START_NS)]
    lidar_period = 1.0 / cfg.lidar.rate_hz
    n_scans = int(np.floor((duration_s - lidar_period) / lidar_period + 1e-9)) + 1
    for k in range(max(n_scans, 0)):
        stamp = START_NS + round(k * lidar_period * 1e9)
        events.append((stamp + round(lidar_period * 1e9) + LIDAR_LATENCY_NS, 1, "lidar", stamp))
    for k in range(int(np.floor(duration_s * cfg.camera.rate_hz + 1e-9)) + 1):
        stamp = START_NS + round((k / cfg.camera.rate_hz + 0.013) * 1e9)
        if stamp <= START_NS + duration_s * 1e9:
            events.append((stamp + CAMERA_LATENCY_NS, 2, "camera", stamp))
    for k in range(int(np.floor(duration_s * cfg.odometry.rate_hz + 1e-9)) + 1):
        stamp = START_NS + round(k / cfg.odometry.rate_hz * 1e9)
        events.append((stamp + ODOM_LATENCY_NS, 3, "odometry", stamp))
    events.sort()
    return events
