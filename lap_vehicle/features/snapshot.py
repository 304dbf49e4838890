"""Scene snapshot: the one input type of the feature builder.

Both producers fill it the same way, so the model sees in deployment what it saw in training:
- the world simulator (`firmware_sim.world`) from ground truth when it generates training data;
- the runtime (`lap_vehicle`) from Kalman tracks, the ego state on the bus and the loaded map.

Everything here is in the local metric map frame (x east, y north, heading counter-clockwise
from +x, radians). The feature builder does the ego-centric transform.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# History length fed to the model: 2 s at 10 Hz including the current step.
HISTORY_STEPS = 21
HISTORY_DT = 0.1  # [s]

AGENT_VEHICLE = 0
AGENT_PEDESTRIAN = 1
AGENT_BICYCLE = 2

STATIC_CONE = 0
STATIC_BARRIER = 1
STATIC_PARKED = 2  # a parked vehicle treated as a static obstacle
STATIC_OTHER = 3

LIGHT_UNKNOWN = 0
LIGHT_GREEN = 1
LIGHT_YELLOW = 2
LIGHT_RED = 3


@dataclass
class EgoState:
    x: float  # [m] map frame
    y: float  # [m]
    heading: float  # [rad]
    vx: float  # [m/s] longitudinal, ego frame
    vy: float = 0.0  # [m/s] lateral, ego frame
    ax: float = 0.0  # [m/s^2] longitudinal
    ay: float = 0.0  # [m/s^2] lateral
    steer: float = 0.0  # [rad] road-wheel angle
    yaw_rate: float = 0.0  # [rad/s]


@dataclass
class AgentHistory:
    """One other road user: ground truth in training, a confirmed track at run time."""

    id: int
    kind: int  # AGENT_VEHICLE / AGENT_PEDESTRIAN / AGENT_BICYCLE
    length: float  # [m]
    width: float  # [m]
    # Oldest first; index HISTORY_STEPS-1 is "now". Invalid steps may hold anything.
    xy: np.ndarray  # [HISTORY_STEPS, 2] m, map frame
    heading: np.ndarray  # [HISTORY_STEPS] rad
    velocity: np.ndarray  # [HISTORY_STEPS, 2] m/s, map frame
    valid: np.ndarray  # [HISTORY_STEPS] bool


@dataclass
class LanePolyline:
    id: int | str
    centerline: np.ndarray  # [N, 2] m, map frame, in driving direction
    left_boundary: np.ndarray  # [N_l, 2] m
    right_boundary: np.ndarray  # [N_r, 2] m
    speed_limit: float | None = None  # [m/s]; None when unknown
    traffic_light: int = LIGHT_UNKNOWN


@dataclass
class StaticObject:
    x: float  # [m]
    y: float  # [m]
    heading: float  # [rad]
    length: float  # [m]
    width: float  # [m]
    kind: int = STATIC_OTHER


@dataclass
class SceneSnapshot:
    timestamp: float  # [s] scene time
    ego: EgoState
    agents: list[AgentHistory] = field(default_factory=list)
    lanes: list[LanePolyline] = field(default_factory=list)
    route_lane_ids: list[int | str] = field(default_factory=list)  # in driving order
    static_objects: list[StaticObject] = field(default_factory=list)
