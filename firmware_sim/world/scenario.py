"""Scenario format: dataclasses plus JSON / JSON.gz load and save with validation.

The format (documented in docs/scenario-format.md) is a local metric map frame (x east, y north,
heading counter-clockwise from +x, radians), a lane graph, optional stop lines / crosswalks /
extra drivable areas, static objects, the ego's route and initial state, agent tracks sampled at
a fixed step (0.1 s) with a validity flag per step, an optional expert ego track and metadata.
Nothing in it is specific to our generator, so converted real driving logs fit too.

Every load validates; errors name the field path and index, e.g.
``agents[3].x: expected 301 values (num_steps), got 300``.
"""
from __future__ import annotations

import gzip
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = "lap-scenario"
FORMAT_VERSION = 1

AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
STATIC_KINDS = ("cone", "barrier", "parked", "other")  # same order as snapshot STATIC_*
LIGHT_STATES = ("unknown", "green", "yellow", "red")  # same order as snapshot LIGHT_*
TURNS = ("straight", "left", "right", "uturn")


class ScenarioFormatError(ValueError):
    """A scenario file does not follow the format; the message names the field and index."""


# ----------------------------------------------------------------------------- dataclasses
@dataclass
class Lane:
    id: int
    centerline: np.ndarray  # [N, 2] m, in driving direction
    left_boundary: np.ndarray  # [N_l, 2] m
    right_boundary: np.ndarray  # [N_r, 2] m
    speed_limit: float | None = None  # [m/s]; None when unknown
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_neighbor: int | None = None  # same-direction lane to the left
    right_neighbor: int | None = None
    is_intersection: bool = False
    turn: str = "straight"  # intersection connectors: manoeuvre, for rules and statistics
    priority: int = 0  # unsignalised conflicts: the higher priority goes first


@dataclass
class StopLine:
    id: int
    lane_id: int
    points: np.ndarray  # [2, 2] m, the line across the lane


@dataclass
class Crosswalk:
    id: int
    polygon: np.ndarray  # [N, 2] m


@dataclass
class Area:
    """Extra drivable area beyond the lane polygons, e.g. an intersection box."""

    id: int
    polygon: np.ndarray  # [N, 2] m
    kind: str = "intersection"


@dataclass
class TrafficLight:
    lane_id: int  # the controlled lane (an intersection connector)
    states: np.ndarray  # [num_steps] int: index into LIGHT_STATES


@dataclass
class StaticObject:
    id: int
    kind: str  # one of STATIC_KINDS
    x: float  # [m]
    y: float  # [m]
    heading: float  # [rad]
    length: float  # [m]
    width: float  # [m]


@dataclass
class EgoInit:
    x: float  # [m]
    y: float  # [m]
    heading: float  # [rad]
    speed: float  # [m/s]


@dataclass
class Track:
    """Per-step states at the scenario step; invalid steps hold zeros."""

    x: np.ndarray  # [T] m
    y: np.ndarray  # [T] m
    heading: np.ndarray  # [T] rad
    vx: np.ndarray  # [T] m/s, map frame
    vy: np.ndarray  # [T] m/s, map frame
    valid: np.ndarray  # [T] bool


@dataclass
class AgentTrack(Track):
    id: int = 0
    type: str = "vehicle"
    length: float = 4.5  # [m]
    width: float = 1.9  # [m]
    lane_path: list[int] | None = None  # lanes it drives through, for reactive (IDM) replay


@dataclass
class MapData:
    lanes: list[Lane]
    stop_lines: list[StopLine] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    areas: list[Area] = field(default_factory=list)

    def lane(self, lane_id: int) -> Lane:
        return self.lane_by_id()[lane_id]

    def lane_by_id(self) -> dict[int, Lane]:
        cache = getattr(self, "_by_id", None)
        if cache is None or len(cache) != len(self.lanes):
            cache = {ln.id: ln for ln in self.lanes}
            object.__setattr__(self, "_by_id", cache)
        return cache


@dataclass
class Scenario:
    id: str
    type: str
    map: MapData
    route: list[int]  # lane ids in driving order (neighbouring lanes of these are allowed too)
    ego: EgoInit  # at start_step
    num_steps: int  # length of every track
    dt: float = 0.1  # [s]
    start_step: int = 0  # the planner takes over here; earlier steps are history
    goal: tuple[float, float] | None = None  # [m]
    ego_length: float = 4.8  # [m]
    ego_width: float = 2.0  # [m]
    static_objects: list[StaticObject] = field(default_factory=list)
    agents: list[AgentTrack] = field(default_factory=list)
    traffic_lights: list[TrafficLight] = field(default_factory=list)
    expert: Track | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        """[s] simulated time from start_step to the last step."""
        return (self.num_steps - 1 - self.start_step) * self.dt

    def light_state(self, lane_id: int, step: int) -> int:
        for tl in self.traffic_lights:
            if tl.lane_id == lane_id:
                return int(tl.states[min(max(step, 0), len(tl.states) - 1)])
        return 0


# ----------------------------------------------------------------------------- serialisation
def _arr(a: np.ndarray, nd: int = 3) -> list:
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


def _track_to_json(t: Track) -> dict:
    return {
        "x": _arr(t.x),
        "y": _arr(t.y),
        "heading": _arr(t.heading, 4),
        "vx": _arr(t.vx),
        "vy": _arr(t.vy),
        "valid": [int(v) for v in np.asarray(t.valid, dtype=bool)],
    }


def scenario_to_dict(s: Scenario) -> dict:
    m = s.map
    d: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "id": s.id,
        "type": s.type,
        "dt": s.dt,
        "num_steps": s.num_steps,
        "start_step": s.start_step,
        "map": {
            "lanes": [
                {
                    "id": ln.id,
                    "centerline": _arr(ln.centerline, 2),
                    "left_boundary": _arr(ln.left_boundary, 2),
                    "right_boundary": _arr(ln.right_boundary, 2),
                    "speed_limit": None if ln.speed_limit is None else round(float(ln.speed_limit), 3),
                    "successors": list(ln.successors),
                    "predecessors": list(ln.predecessors),
                    "left_neighbor": ln.left_neighbor,
                    "right_neighbor": ln.right_neighbor,
                    "is_intersection": bool(ln.is_intersection),
                    "turn": ln.turn,
                    "priority": int(ln.priority),
                }
                for ln in m.lanes
            ],
            "stop_lines": [{"id": sl.id, "lane_id": sl.lane_id, "points": _arr(sl.points, 2)} for sl in m.stop_lines],
            "crosswalks": [{"id": c.id, "polygon": _arr(c.polygon, 2)} for c in m.crosswalks],
            "areas": [{"id": a.id, "kind": a.kind, "polygon": _arr(a.polygon, 2)} for a in m.areas],
        },
        "route": list(s.route),
        "goal": None if s.goal is None else [round(float(s.goal[0]), 3), round(float(s.goal[1]), 3)],
        "ego": {
            "x": round(s.ego.x, 3),
            "y": round(s.ego.y, 3),
            "heading": round(s.ego.heading, 4),
            "speed": round(s.ego.speed, 3),
            "length": s.ego_length,
            "width": s.ego_width,
        },
        "static_objects": [
            {
                "id": o.id,
                "kind": o.kind,
                "x": round(o.x, 3),
                "y": round(o.y, 3),
                "heading": round(o.heading, 4),
                "length": round(o.length, 3),
                "width": round(o.width, 3),
            }
            for o in s.static_objects
        ],
        "agents": [
            {
                "id": a.id,
                "type": a.type,
                "length": round(a.length, 3),
                "width": round(a.width, 3),
                **_track_to_json(a),
                **({"lane_path": list(a.lane_path)} if a.lane_path is not None else {}),
            }
            for a in s.agents
        ],
        "traffic_lights": [{"lane_id": tl.lane_id, "states": [int(v) for v in tl.states]} for tl in s.traffic_lights],
        "expert": None if s.expert is None else _track_to_json(s.expert),
        "metadata": s.metadata,
    }
    return d


def save_scenario(s: Scenario, path: str | Path) -> Path:
    """Write JSON; gzip when the name ends in .gz. Written to a temporary name, then renamed."""
    path = Path(path)
    text = json.dumps(scenario_to_dict(s), separators=(",", ":"))
    tmp = path.with_name(path.name + ".tmp")
    if path.name.endswith(".gz"):
        with gzip.open(tmp, "wt", encoding="utf-8", compresslevel=6) as f:
            f.write(text)
    else:
        tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8") as f:
                data = json.load(f)
        else:
            data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, EOFError) as e:
        raise ScenarioFormatError(f"{path}: cannot read JSON: {e}") from e
    try:
        return scenario_from_dict(data)
    except ScenarioFormatError as e:
        raise ScenarioFormatError(f"{path}: {e}") from None


# ----------------------------------------------------------------------------- validation
class _V:
    """Small typed accessors that raise ScenarioFormatError naming the field path."""

    @staticmethod
    def get(d: Any, key: str, where: str, required: bool = True, default: Any = None) -> Any:
        if not isinstance(d, dict):
            raise ScenarioFormatError(f"{where or '<root>'}: expected an object, got {type(d).__name__}")
        if key not in d or (d[key] is None and required):
            if required:
                raise ScenarioFormatError(f"{where + '.' if where else ''}{key}: missing required field")
            return default
        return d[key]

    @staticmethod
    def num(v: Any, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioFormatError(f"{where}: expected a finite number, got {v!r}")
        if not lo <= v <= hi:
            raise ScenarioFormatError(f"{where}: {v} outside [{lo}, {hi}]")
        return float(v)

    @staticmethod
    def int_(v: Any, where: str, lo: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioFormatError(f"{where}: expected an integer, got {v!r}")
        if lo is not None and v < lo:
            raise ScenarioFormatError(f"{where}: {v} < {lo}")
        return int(v)

    @staticmethod
    def str_(v: Any, where: str, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(v, str):
            raise ScenarioFormatError(f"{where}: expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise ScenarioFormatError(f"{where}: {v!r} not one of {list(choices)}")
        return v

    @staticmethod
    def points(v: Any, where: str, min_len: int = 2) -> np.ndarray:
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise ScenarioFormatError(f"{where}: expected a list of [x, y] points") from None
        if a.ndim != 2 or a.shape[1] != 2:
            raise ScenarioFormatError(f"{where}: expected shape [N, 2], got {list(a.shape)}")
        if a.shape[0] < min_len:
            raise ScenarioFormatError(f"{where}: expected at least {min_len} points, got {a.shape[0]}")
        bad = np.nonzero(~np.isfinite(a).all(axis=1))[0]
        if bad.size:
            raise ScenarioFormatError(f"{where}[{int(bad[0])}]: non-finite coordinate")
        return a

    @staticmethod
    def series(v: Any, where: str, n: int, kind: str = "float") -> np.ndarray:
        if not isinstance(v, list):
            raise ScenarioFormatError(f"{where}: expected a list of {n} values (num_steps)")
        if len(v) != n:
            raise ScenarioFormatError(f"{where}: expected {n} values (num_steps), got {len(v)}")
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            for i, x in enumerate(v):
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise ScenarioFormatError(f"{where}[{i}]: expected a number, got {x!r}") from None
            raise ScenarioFormatError(f"{where}: expected numbers") from None
        if a.ndim != 1:
            raise ScenarioFormatError(f"{where}: expected a flat list")
        bad = np.nonzero(~np.isfinite(a))[0]
        if bad.size:
            raise ScenarioFormatError(f"{where}[{int(bad[0])}]: non-finite value")
        if kind == "bool":
            badb = np.nonzero((a != 0) & (a != 1))[0]
            if badb.size:
                raise ScenarioFormatError(f"{where}[{int(badb[0])}]: expected 0 or 1, got {v[int(badb[0])]!r}")
            return a.astype(bool)
        if kind == "light":
            badl = np.nonzero((a < 0) | (a >= len(LIGHT_STATES)) | (a != np.round(a)))[0]
            if badl.size:
                raise ScenarioFormatError(
                    f"{where}[{int(badl[0])}]: expected a light state 0..{len(LIGHT_STATES) - 1}, got {v[int(badl[0])]!r}"
                )
            return a.astype(np.int8)
        return a

    @staticmethod
    def id_list(v: Any, where: str) -> list[int]:
        if not isinstance(v, list):
            raise ScenarioFormatError(f"{where}: expected a list of lane ids")
        return [_V.int_(x, f"{where}[{i}]") for i, x in enumerate(v)]


def _track_from(d: dict, where: str, n: int) -> dict:
    g = _V.get
    return {
        "x": _V.series(g(d, "x", where), f"{where}.x", n),
        "y": _V.series(g(d, "y", where), f"{where}.y", n),
        "heading": _V.series(g(d, "heading", where), f"{where}.heading", n),
        "vx": _V.series(g(d, "vx", where), f"{where}.vx", n),
        "vy": _V.series(g(d, "vy", where), f"{where}.vy", n),
        "valid": _V.series(g(d, "valid", where), f"{where}.valid", n, "bool"),
    }


def scenario_from_dict(d: Any) -> Scenario:
    g, V = _V.get, _V
    fmt = g(d, "format", "")
    if fmt != FORMAT_NAME:
        raise ScenarioFormatError(f"format: expected {FORMAT_NAME!r}, got {fmt!r}")
    ver = V.int_(g(d, "version", ""), "version", 1)
    if ver > FORMAT_VERSION:
        raise ScenarioFormatError(f"version: {ver} is newer than supported {FORMAT_VERSION}")
    sid = V.str_(g(d, "id", ""), "id")
    stype = V.str_(g(d, "type", ""), "type")
    dt = V.num(g(d, "dt", ""), "dt", 1e-3, 10.0)
    n = V.int_(g(d, "num_steps", ""), "num_steps", 2)
    start = V.int_(g(d, "start_step", "", False, 0), "start_step", 0)
    if start >= n - 1:
        raise ScenarioFormatError(f"start_step: {start} must be < num_steps - 1 = {n - 1}")

    m = g(d, "map", "")
    lanes_raw = g(m, "lanes", "map")
    if not isinstance(lanes_raw, list) or not lanes_raw:
        raise ScenarioFormatError("map.lanes: expected a non-empty list")
    lanes: list[Lane] = []
    for i, ld in enumerate(lanes_raw):
        w = f"map.lanes[{i}]"
        sl = g(ld, "speed_limit", w, False)
        lanes.append(
            Lane(
                id=V.int_(g(ld, "id", w), f"{w}.id"),
                centerline=V.points(g(ld, "centerline", w), f"{w}.centerline"),
                left_boundary=V.points(g(ld, "left_boundary", w), f"{w}.left_boundary"),
                right_boundary=V.points(g(ld, "right_boundary", w), f"{w}.right_boundary"),
                speed_limit=None if sl is None else V.num(sl, f"{w}.speed_limit", 0.0, 100.0),
                successors=V.id_list(g(ld, "successors", w, False, []), f"{w}.successors"),
                predecessors=V.id_list(g(ld, "predecessors", w, False, []), f"{w}.predecessors"),
                left_neighbor=None
                if g(ld, "left_neighbor", w, False) is None
                else V.int_(ld["left_neighbor"], f"{w}.left_neighbor"),
                right_neighbor=None
                if g(ld, "right_neighbor", w, False) is None
                else V.int_(ld["right_neighbor"], f"{w}.right_neighbor"),
                is_intersection=bool(g(ld, "is_intersection", w, False, False)),
                turn=V.str_(g(ld, "turn", w, False, "straight"), f"{w}.turn", TURNS),
                priority=V.int_(g(ld, "priority", w, False, 0), f"{w}.priority"),
            )
        )
    ids: dict[int, int] = {}
    for i, ln in enumerate(lanes):
        if ln.id in ids:
            raise ScenarioFormatError(f"map.lanes[{i}].id: duplicate lane id {ln.id} (also map.lanes[{ids[ln.id]}])")
        ids[ln.id] = i
    for i, ln in enumerate(lanes):
        w = f"map.lanes[{i}]"
        for key in ("successors", "predecessors"):
            for j, ref in enumerate(getattr(ln, key)):
                if ref not in ids:
                    raise ScenarioFormatError(f"{w}.{key}[{j}]: unknown lane id {ref}")
        for key in ("left_neighbor", "right_neighbor"):
            ref = getattr(ln, key)
            if ref is not None and ref not in ids:
                raise ScenarioFormatError(f"{w}.{key}: unknown lane id {ref}")

    stop_lines = []
    for i, sd in enumerate(g(m, "stop_lines", "map", False, []) or []):
        w = f"map.stop_lines[{i}]"
        lid = V.int_(g(sd, "lane_id", w), f"{w}.lane_id")
        if lid not in ids:
            raise ScenarioFormatError(f"{w}.lane_id: unknown lane id {lid}")
        pts = V.points(g(sd, "points", w), f"{w}.points")
        stop_lines.append(StopLine(id=V.int_(g(sd, "id", w), f"{w}.id"), lane_id=lid, points=pts))
    crosswalks = []
    for i, cd in enumerate(g(m, "crosswalks", "map", False, []) or []):
        w = f"map.crosswalks[{i}]"
        crosswalks.append(
            Crosswalk(id=V.int_(g(cd, "id", w), f"{w}.id"), polygon=V.points(g(cd, "polygon", w), f"{w}.polygon", 3))
        )
    areas = []
    for i, ad in enumerate(g(m, "areas", "map", False, []) or []):
        w = f"map.areas[{i}]"
        areas.append(
            Area(
                id=V.int_(g(ad, "id", w), f"{w}.id"),
                polygon=V.points(g(ad, "polygon", w), f"{w}.polygon", 3),
                kind=V.str_(g(ad, "kind", w, False, "intersection"), f"{w}.kind"),
            )
        )
    mapdata = MapData(lanes=lanes, stop_lines=stop_lines, crosswalks=crosswalks, areas=areas)

    route = V.id_list(g(d, "route", ""), "route")
    if not route:
        raise ScenarioFormatError("route: expected at least one lane id")
    for j, lid in enumerate(route):
        if lid not in ids:
            raise ScenarioFormatError(f"route[{j}]: unknown lane id {lid}")
    goal_raw = g(d, "goal", "", False)
    goal = None
    if goal_raw is not None:
        if not isinstance(goal_raw, list) or len(goal_raw) != 2:
            raise ScenarioFormatError("goal: expected [x, y]")
        goal = (V.num(goal_raw[0], "goal[0]"), V.num(goal_raw[1], "goal[1]"))

    e = g(d, "ego", "")
    ego = EgoInit(
        x=V.num(g(e, "x", "ego"), "ego.x"),
        y=V.num(g(e, "y", "ego"), "ego.y"),
        heading=V.num(g(e, "heading", "ego"), "ego.heading"),
        speed=V.num(g(e, "speed", "ego"), "ego.speed", 0.0, 100.0),
    )
    ego_len = V.num(g(e, "length", "ego", False, 4.8), "ego.length", 0.5, 30.0)
    ego_wid = V.num(g(e, "width", "ego", False, 2.0), "ego.width", 0.3, 5.0)

    statics = []
    for i, od in enumerate(g(d, "static_objects", "", False, []) or []):
        w = f"static_objects[{i}]"
        statics.append(
            StaticObject(
                id=V.int_(g(od, "id", w), f"{w}.id"),
                kind=V.str_(g(od, "kind", w, False, "other"), f"{w}.kind", STATIC_KINDS),
                x=V.num(g(od, "x", w), f"{w}.x"),
                y=V.num(g(od, "y", w), f"{w}.y"),
                heading=V.num(g(od, "heading", w), f"{w}.heading"),
                length=V.num(g(od, "length", w), f"{w}.length", 0.01, 50.0),
                width=V.num(g(od, "width", w), f"{w}.width", 0.01, 20.0),
            )
        )

    agents = []
    seen: dict[int, int] = {}
    for i, ad in enumerate(g(d, "agents", "", False, []) or []):
        w = f"agents[{i}]"
        aid = V.int_(g(ad, "id", w), f"{w}.id")
        if aid in seen:
            raise ScenarioFormatError(f"{w}.id: duplicate agent id {aid} (also agents[{seen[aid]}])")
        seen[aid] = i
        lp = g(ad, "lane_path", w, False)
        if lp is not None:
            lp = V.id_list(lp, f"{w}.lane_path")
            for j, lid in enumerate(lp):
                if lid not in ids:
                    raise ScenarioFormatError(f"{w}.lane_path[{j}]: unknown lane id {lid}")
        agents.append(
            AgentTrack(
                id=aid,
                type=V.str_(g(ad, "type", w), f"{w}.type", AGENT_TYPES),
                length=V.num(g(ad, "length", w), f"{w}.length", 0.05, 30.0),
                width=V.num(g(ad, "width", w), f"{w}.width", 0.05, 5.0),
                lane_path=lp,
                **_track_from(ad, w, n),
            )
        )

    lights = []
    for i, td in enumerate(g(d, "traffic_lights", "", False, []) or []):
        w = f"traffic_lights[{i}]"
        lid = V.int_(g(td, "lane_id", w), f"{w}.lane_id")
        if lid not in ids:
            raise ScenarioFormatError(f"{w}.lane_id: unknown lane id {lid}")
        lights.append(TrafficLight(lane_id=lid, states=V.series(g(td, "states", w), f"{w}.states", n, "light")))

    ex = g(d, "expert", "", False)
    expert = None if ex is None else Track(**_track_from(ex, "expert", n))
    meta = g(d, "metadata", "", False, {}) or {}
    if not isinstance(meta, dict):
        raise ScenarioFormatError("metadata: expected an object")
    return Scenario(
        id=sid,
        type=stype,
        map=mapdata,
        route=route,
        ego=ego,
        num_steps=n,
        dt=dt,
        start_step=start,
        goal=goal,
        ego_length=ego_len,
        ego_width=ego_wid,
        static_objects=statics,
        agents=agents,
        traffic_lights=lights,
        expert=expert,
        metadata=meta,
    )
