"""Camera trajectories: a loop along the block's road (or an ellipse in a room) with lane offset,
direction, height, heading/pitch offsets and small smooth jitter. Poses are camera-to-world 4x4
with OpenCV camera axes (x right, y down, z forward) in the z-up world.
"""

from __future__ import annotations

import numpy as np

from .world import World, _rounded_rect, loop_length

default_conf = {
    "lane_offset_m": 0.0,   # + = towards the outer ring (right of a counter-clockwise loop)
    "height_m": 1.6,
    "reverse": False,       # clockwise instead of counter-clockwise
    "yaw_offset_deg": 0.0,  # heading relative to the direction of travel (+ = to the left)
    "pitch_deg": -3.0,
    "start_frac": 0.0,      # where on the loop the scan starts
    "coverage": 1.0,        # fraction of the loop covered
    "jitter_m": 0.05, "jitter_deg": 1.0,
    "sweep_deg": 0.0,       # slow sinusoidal look left/right (amplitude)
}

# The capture interval a scan's consecutive frames stand for (2 Hz: frames ≈ 0.15 m apart, a slow walk);
# what the track check (`server.teacher.track`) takes as their capture times
FRAME_INTERVAL_S = 0.5


def look_rotation(forward: np.ndarray) -> np.ndarray:
    """R_wc with columns (right, down, forward) for a z-up world, no roll."""
    f = forward / np.linalg.norm(forward)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return np.stack([r, d, f], 1)


def _smooth(rng: np.random.Generator, n: int, dims: int, periods=(60.0, 23.0, 9.0)) -> np.ndarray:
    """Smooth zero-mean noise in about [-1, 1]: a few sinusoids with random phases."""
    i = np.arange(n)[:, None]
    out = np.zeros((n, dims))
    for k, p in enumerate(periods):
        ph = rng.uniform(0, 2 * np.pi, dims)[None]
        out += np.sin(2 * np.pi * i / p + ph) / (k + 1.5)
    return out / 1.2


def poses(world: World, num_frames: int, rng: np.random.Generator, conf: dict | None = None) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses, consecutive along the path."""
    c = {**default_conf, **(conf or {})}
    P0 = world.path
    s_frac = c["start_frac"] + c["coverage"] * np.arange(num_frames) / num_frames
    if P0["type"] == "loop":
        Ltot = loop_length(P0["half_x"], P0["half_y"], P0["corner_radius"])
        s = s_frac * Ltot
        if c["reverse"]:
            s = -s
        P, T = _rounded_rect(P0["half_x"], P0["half_y"], P0["corner_radius"], s)
        right = np.stack([T[:, 1], -T[:, 0]], 1)  # right of the ccw tangent = outward
        P = P + right * c["lane_offset_m"]
        if c["reverse"]:
            T = -T
    else:  # ellipse in a room
        th = 2 * np.pi * s_frac * (-1 if c["reverse"] else 1)
        rx, ry = P0["rx"] + c["lane_offset_m"], P0["ry"] + c["lane_offset_m"]
        P = np.stack([rx * np.cos(th), ry * np.sin(th)], 1)
        T = np.stack([-rx * np.sin(th), ry * np.cos(th)], 1) * (-1 if c["reverse"] else 1)
        T /= np.linalg.norm(T, axis=1, keepdims=True)
    jp = _smooth(rng, num_frames, 3) * c["jitter_m"]
    ja = np.radians(_smooth(rng, num_frames, 2) * c["jitter_deg"])
    yaw = np.arctan2(T[:, 1], T[:, 0]) + np.radians(c["yaw_offset_deg"]) + ja[:, 0]
    yaw += np.radians(c["sweep_deg"]) * np.sin(2 * np.pi * np.arange(num_frames) / 40.0)
    pitch = np.radians(c["pitch_deg"]) + ja[:, 1]
    out = np.tile(np.eye(4), (num_frames, 1, 1))
    for i in range(num_frames):
        fwd = np.array([np.cos(yaw[i]) * np.cos(pitch[i]), np.sin(yaw[i]) * np.cos(pitch[i]), np.sin(pitch[i])])
        out[i, :3, :3] = look_rotation(fwd)
        out[i, :3, 3] = [P[i, 0] + jp[i, 0], P[i, 1] + jp[i, 1], c["height_m"] + jp[i, 2] * 0.5]
    return out


def extent(centres: np.ndarray) -> float:
    """Scene extent: diagonal of the axis-aligned bounding box of all camera centres (m)."""
    return float(np.linalg.norm(centres.max(0) - centres.min(0)))
