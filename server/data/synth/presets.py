"""Dataset presets: scenes (world builders) and scans (conditions + trajectory + role).

Conditions mirror the ConDo paper's splits (Office Loop / Neighborhood, Table 8): training scans
share one season; inference scans change season, time of day, exposure, weather, occluders and
construction. Inference trajectories are offset 0.5-2 m / ±15° from training ones (the rebuilt scan keeps
to the training lanes' span: only the world changed), except in ``pose-change`` where lanes, direction
and height differ.
"""

from __future__ import annotations

from .conditions import make as C

INTRINSICS = {"width": 320, "height": 240, "fx": 260.0, "fy": 260.0, "cx": 160.0, "cy": 120.0}

# Full-loop scans: 720 frames over a ~105 m loop is a frame every ~0.15 m (a walking camera at ~10 Hz), so
# a held-out 16-frame chunk is ~2.3 m of trajectory, as in the paper's video-rate datasets; at 240 frames it
# was ~7 m, and held-out error measured extrapolation across corners, not localisation.
LOOP_FRAMES = 720

_BLOCK_A = {"half_x": 16.0, "half_y": 12.0}
_BLOCK_SMALL = {"half_x": 13.0, "half_y": 10.0}
_BLOCK_B = {"half_x": 20.0, "half_y": 8.5, "road_width": 8.0, "buildings_per_side": (3, 5),
            "height_range": (6.0, 14.0), "furniture": 10}


def _scan(role, cond, traj, desc, frames=LOOP_FRAMES):
    return {"role": role, "conditions": cond, "trajectory": traj, "description": desc, "num_frames": frames}


def _partial_loop(scene: str, frames: int, lane_offset_m: float) -> list:
    """The small presets' shared scans over 40 % of the loop: spring sunny and overcast (training), summer
    over-exposed morning (inference)."""
    return [
        (scene, _scan("train", C(weather="sunny"), {"coverage": 0.4}, "spring, sunny", frames)),
        (scene, _scan("train", C(weather="overcast"),
                      {"coverage": 0.4, "lane_offset_m": lane_offset_m, "start_frac": 0.005}, "spring, overcast",
                      frames)),
        (scene, _scan("inference", C(season="summer", time="morning", weather="sunny", exposure=2.2),
                      {"coverage": 0.4, "lane_offset_m": -0.6, "yaw_offset_deg": 6, "start_frac": 0.003},
                      "summer, over-exposed morning", frames)),
    ]


def _night(scene: str, traj: dict, frames: int = LOOP_FRAMES) -> tuple:
    """Night: no sun, sodium street lights 4.5 m above both kerbs, lit windows, sensor noise (issue 15)."""
    return (scene, _scan("inference", C(time="night", weather="clear"), traj,
                         "night, street lights, lit windows", frames))


def _rebuilt(scene: str) -> tuple:
    """Two corners of the block rebuilt, on a sunny spring day along a lane within the training lanes' span:
    the scan is right except where the world changed, and there Train-only fails by metres (mean ≥ 4× median,
    issue 14; docs/results.md, "A probe for issue 14's catastrophic condition")."""
    return (scene, _scan("inference", C(weather="sunny", sun_elevation_deg=40, sun_azimuth_deg=150,
                                        construction=["rebuilt_corners"]),
                         {"lane_offset_m": 0.3, "yaw_offset_deg": -3, "start_frac": 0.008},
                         "spring, sunny, two corners rebuilt"))


def _heavy_snow(scene: str, traj: dict, frames: int = LOOP_FRAMES) -> tuple:
    """Heavy snow: deep fresh cover on the ground and ledges, overcast, falling snow thinning contrast."""
    return (scene, _scan("inference", C(season="winter", weather="heavy_snow"), traj,
                         "winter, heavy snow", frames))


# The night scan of `smoke` is short: one scan that breaks SIFT, for the teacher's tests, at a sane render cost.
SMOKE_NIGHT_FRAMES = 24
# Frames per demo scan: 192 over 40 % of the loop, so each scan holds out two 16-frame chunks (docs/demo.md)
DEMO_FRAMES = 192

PRESETS: dict[str, dict] = {
    # smoke and demo cover 40 % of the loop with the same frame count as a long scan would use for all of
    # it: dense enough that a held-out chunk is a few metres of trajectory, not a corner the APR never saw,
    # so what a round changes is measurable at test and demo sizes
    "smoke": {
        "scenes": {"smoke": {"kind": "outdoor", "builder": "block", "conf": _BLOCK_SMALL}},
        "scans": _partial_loop("smoke", 64, lane_offset_m=0.5) + [
            _night("smoke", {"coverage": 0.15, "lane_offset_m": 0.4, "yaw_offset_deg": -5, "start_frac": 0.06},
                   SMOKE_NIGHT_FRAMES)],
    },
    # demo: the two spring training scans and two inference scans, heavy snow first (Train-only fails there,
    # ~9 m), then night (street lights: the condition SIFT cannot label); 4 scans keep `make demo` within
    # 10 min with a Train-only model trained to convergence (docs/demo.md: the orders and scans measured)
    "demo": {
        "scenes": {"demo": {"kind": "outdoor", "builder": "block", "conf": _BLOCK_SMALL}},
        "scans": _partial_loop("demo", DEMO_FRAMES, lane_offset_m=0.6)[:2] + [
            _heavy_snow("demo", {"coverage": 0.4, "lane_offset_m": 1.0, "yaw_offset_deg": -8, "start_frac": 0.004},
                        DEMO_FRAMES),
            _night("demo", {"coverage": 0.4, "lane_offset_m": 0.4, "yaw_offset_deg": -5, "start_frac": 0.002},
                   DEMO_FRAMES),
        ],
    },
    "office-loop": {
        "scenes": {"office-loop": {"kind": "outdoor", "builder": "block", "conf": _BLOCK_A}},
        "scans": [
            ("office-loop", _scan("train", C(weather="sunny", sun_azimuth_deg=135), {}, "spring, sunny")),
            ("office-loop", _scan("train", C(weather="overcast"), {"lane_offset_m": 0.7, "start_frac": 0.01},
                                  "spring, overcast")),
            ("office-loop", _scan("train", C(weather="sunny", sun_elevation_deg=25, sun_azimuth_deg=230),
                                  {"lane_offset_m": -0.6, "yaw_offset_deg": 5, "start_frac": 0.02},
                                  "spring, sunny late afternoon")),
            ("office-loop", _scan("inference", C(season="summer", time="morning", weather="sunny", exposure=2.2,
                                            sun_azimuth_deg=60),
                                  {"lane_offset_m": 1.2, "yaw_offset_deg": -10},
                                  "summer, sunny morning, over-exposed")),
            ("office-loop", _scan("inference", C(season="winter", weather="snow", sun_elevation_deg=18,
                                            construction=["billboard"]),
                                  {"lane_offset_m": -1.0, "yaw_offset_deg": 12, "start_frac": 0.015},
                                  "winter, snowy afternoon, billboard added")),
            ("office-loop", _scan("inference", C(season="winter", weather="sunny", sun_elevation_deg=15,
                                            sun_azimuth_deg=200, occluders=10, construction=["scaffold_panel"]),
                                  {"lane_offset_m": 1.8, "yaw_offset_deg": 6, "height_m": 1.9},
                                  "winter, sunny afternoon, low sun, traffic, new panel")),
            _night("office-loop", {"lane_offset_m": 0.5, "yaw_offset_deg": -6, "start_frac": 0.012}),
            _heavy_snow("office-loop", {"lane_offset_m": -0.4, "yaw_offset_deg": 8, "start_frac": 0.018}),
            _rebuilt("office-loop"),  # last: the scans before it render as they did before it was added
        ],
    },
    "neighborhood": {
        "scenes": {"neighborhood": {"kind": "outdoor", "builder": "block", "conf": _BLOCK_B}},
        "scans": [
            ("neighborhood", _scan("train", C(weather="sunny"), {}, "spring, sunny")),
            ("neighborhood", _scan("train", C(season="fall", weather="overcast"),
                                   {"lane_offset_m": 0.8, "start_frac": 0.01}, "fall, overcast")),
            ("neighborhood", _scan("train", C(season="fall", weather="sunny", sun_elevation_deg=30,
                                              sun_azimuth_deg=250),
                                   {"lane_offset_m": -0.7, "start_frac": 0.02}, "fall, sunny")),
            ("neighborhood", _scan("inference", C(season="winter", time="morning", weather="cloudy", snow=0.35),
                                   {"lane_offset_m": 1.0, "yaw_offset_deg": -12}, "winter, cloudy morning")),
            ("neighborhood", _scan("inference", C(season="winter", weather="sunny", sun_elevation_deg=14, snow=0.5,
                                             occluders=8),
                                   {"lane_offset_m": -1.2, "yaw_offset_deg": 10}, "winter, sunny")),
            ("neighborhood", _scan("inference", C(time="evening", weather="cloudy", lit_windows=0.2,
                                             construction=["billboard"]),
                                   {"lane_offset_m": 0.6, "yaw_offset_deg": 14}, "spring, cloudy evening")),
            ("neighborhood", _scan("inference", C(time="evening", weather="rain", lit_windows=0.3, occluders=6,
                                             exposure=0.7),
                                   {"lane_offset_m": -0.5, "yaw_offset_deg": -15, "height_m": 1.8},
                                   "spring, cloudy rainy evening, traffic")),
            _night("neighborhood", {"lane_offset_m": 0.5, "yaw_offset_deg": -8, "start_frac": 0.012}),
            _heavy_snow("neighborhood", {"lane_offset_m": -0.6, "yaw_offset_deg": 9, "start_frac": 0.018}),
            _rebuilt("neighborhood"),
        ],
    },
    "pose-change": {
        "scenes": {"block": {"kind": "outdoor", "builder": "block", "conf": _BLOCK_A},
                   "room": {"kind": "indoor", "builder": "room", "conf": {}}},
        "scans": [
            ("block", _scan("train", C(weather="sunny"), {"lane_offset_m": -1.7}, "inner lane, ccw")),
            ("block", _scan("train", C(weather="overcast"), {"lane_offset_m": -1.2, "start_frac": 0.01},
                            "inner lane, ccw, overcast")),
            ("block", _scan("inference", C(weather="sunny", sun_elevation_deg=30),
                            {"lane_offset_m": 1.7, "reverse": True}, "outer lane, reversed direction")),
            ("block", _scan("inference", C(weather="overcast"),
                            {"lane_offset_m": 0.0, "height_m": 3.0, "pitch_deg": -8},
                            "centre line, 3 m high")),
            ("room", _scan("train", C(weather="overcast", sun_elevation_deg=80),
                           {"pitch_deg": -5, "yaw_offset_deg": 25},
                           "room, ccw looking outward")),
            ("room", _scan("train", C(weather="overcast", sun_elevation_deg=80),
                           {"pitch_deg": -5, "yaw_offset_deg": 25, "lane_offset_m": 0.3, "start_frac": 0.01},
                           "room, ccw, wider")),
            ("room", _scan("inference", C(weather="overcast", sun_elevation_deg=80, construction=["new_panel"]),
                           {"reverse": True, "yaw_offset_deg": -25, "lane_offset_m": -0.4, "height_m": 1.2},
                           "room, reversed, lower, new panel")),
        ],
    },
}
