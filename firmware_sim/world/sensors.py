"""Sensor model: an object list from ground truth, as a radar/camera fusion ECU would send it.

Ego frame (x forward, y left); velocity is over ground, expressed in the ego frame (the DBC's
OBJECT_GENERAL convention). Range and field-of-view limits, a rough occlusion test (an object
is hidden when closer objects cover most of its angular extent), Gaussian position / velocity /
heading noise growing with range, random dropouts, Poisson false positives, sensor-side track
ids 0..255 that persist while an object stays visible. Deterministic by (seed, cycle).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import box_corners, wrap

CLASS_UNKNOWN, CLASS_VEHICLE, CLASS_PEDESTRIAN, CLASS_BICYCLE, CLASS_STATIC = 0, 1, 2, 3, 4
CLASS_OF = {"vehicle": CLASS_VEHICLE, "pedestrian": CLASS_PEDESTRIAN, "bicycle": CLASS_BICYCLE, "static": CLASS_STATIC}
MAX_OBJECTS = 32  # per cycle (the DBC's NUM_OBJECTS range)


@dataclass
class SensorConfig:
    range_m: float = 120.0  # [m]
    fov_deg: float = 360.0  # total horizontal field of view, centred on the ego's heading
    pos_sigma: float = 0.10  # [m] at zero range
    pos_sigma_per_m: float = 0.003  # [m per m of range]
    vel_sigma: float = 0.20  # [m/s]
    heading_sigma: float = 0.03  # [rad]
    dropout: float = 0.03  # probability an object is missing in a cycle
    false_positive_rate: float = 0.05  # expected false objects per cycle
    occlusion: bool = True
    occluded_fraction: float = 0.85  # hidden when this share of its angular extent is covered
    max_objects: int = MAX_OBJECTS
    id_timeout_cycles: int = 40  # a sensor id is released after this many cycles unseen (2 s)


@dataclass
class SensorObject:
    obj_id: int  # sensor track id 0..255
    x: float  # [m] ego frame
    y: float  # [m]
    vx: float  # [m/s] over ground, ego frame
    vy: float  # [m/s]
    heading: float  # [rad] relative to the ego heading
    length: float  # [m]
    width: float  # [m]
    cls: int
    exist_prob: float
    truth_id: int | None = None  # ground-truth id (None for a false positive); not on the bus


@dataclass
class SensorModel:
    config: SensorConfig = field(default_factory=SensorConfig)
    seed: int = 0
    _ids: dict = field(default_factory=dict)  # truth key -> (sensor id, last cycle seen)

    def _sensor_id(self, key, cycle: int) -> int:
        cfg = self.config
        for k, (sid, last) in list(self._ids.items()):
            if cycle - last > cfg.id_timeout_cycles:
                del self._ids[k]
        if key in self._ids:
            sid = self._ids[key][0]
        else:
            used = {v[0] for v in self._ids.values()}
            sid = next(i for i in range(256) if i not in used)
        self._ids[key] = (sid, cycle)
        return sid

    def measure(self, cycle: int, ego_x: float, ego_y: float, ego_hd: float, agents: list, statics: list = ()) -> list[SensorObject]:
        """agents: rows (id, type, length, width, x, y, heading, vx, vy); statics: StaticObject."""
        cfg = self.config
        rng = np.random.default_rng([self.seed, cycle])
        rows = [(("a", r[0]), r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]) for r in agents]
        rows += [(("s", o.id), "static", o.length, o.width, o.x, o.y, o.heading, 0.0, 0.0) for o in statics]
        if not rows:
            rows_arr = np.zeros((0, 7))
        else:
            rows_arr = np.array([r[2:9] for r in rows], dtype=float)  # l, w, x, y, h, vx, vy
        c, s = math.cos(ego_hd), math.sin(ego_hd)
        out: list[SensorObject] = []
        if len(rows):
            dx, dy = rows_arr[:, 2] - ego_x, rows_arr[:, 3] - ego_y
            ex, ey = dx * c + dy * s, -dx * s + dy * c
            rng_m = np.hypot(ex, ey)
            bearing = np.arctan2(ey, ex)
            vis = (rng_m <= cfg.range_m) & (np.abs(bearing) <= math.radians(cfg.fov_deg) / 2 + 1e-9) & (rng_m > 0.5)
            if cfg.occlusion:
                vis &= ~self._occluded(rows_arr, ego_x, ego_y, rng_m)
            order = np.argsort(rng_m)
            for i in order:
                if not vis[i] or rng.random() < cfg.dropout:
                    continue
                key, kind = rows[i][0], rows[i][1]
                sig = cfg.pos_sigma + cfg.pos_sigma_per_m * rng_m[i]
                vx_m, vy_m = rows_arr[i, 5], rows_arr[i, 6]
                out.append(SensorObject(
                    obj_id=self._sensor_id(key, cycle),
                    x=float(ex[i] + rng.normal(0, sig)),
                    y=float(ey[i] + rng.normal(0, sig)),
                    vx=float(vx_m * c + vy_m * s + rng.normal(0, cfg.vel_sigma)),
                    vy=float(-vx_m * s + vy_m * c + rng.normal(0, cfg.vel_sigma)),
                    heading=float(wrap(rows_arr[i, 4] - ego_hd + rng.normal(0, cfg.heading_sigma))),
                    length=float(rows_arr[i, 0]),
                    width=float(rows_arr[i, 1]),
                    cls=CLASS_OF.get(kind, CLASS_UNKNOWN),
                    exist_prob=float(np.clip(0.99 - 0.002 * rng_m[i] + rng.normal(0, 0.01), 0.5, 1.0)),
                    truth_id=int(key[1]) if key[0] == "a" else None,
                ))
        # false positives: clutter at random positions in the field of view
        for _ in range(rng.poisson(cfg.false_positive_rate)):
            r = float(rng.uniform(5.0, cfg.range_m))
            b = float(rng.uniform(-1, 1) * math.radians(cfg.fov_deg) / 2)
            out.append(SensorObject(obj_id=self._sensor_id(("fp", cycle, len(out)), cycle), x=r * math.cos(b), y=r * math.sin(b),
                                    vx=float(rng.normal(0, 1.0)), vy=float(rng.normal(0, 1.0)), heading=float(rng.uniform(-math.pi, math.pi)),
                                    length=float(rng.uniform(0.5, 4.5)), width=float(rng.uniform(0.5, 2.0)), cls=CLASS_UNKNOWN,
                                    exist_prob=float(rng.uniform(0.2, 0.6))))
        out.sort(key=lambda o: o.x * o.x + o.y * o.y)
        return out[: cfg.max_objects]

    def _occluded(self, a: np.ndarray, ox: float, oy: float, rng_m: np.ndarray) -> np.ndarray:
        """Angular-coverage occlusion from the sensor origin, vectorised over pairs."""
        n = len(a)
        corners = box_corners(a[:, 2], a[:, 3], a[:, 4], a[:, 0], a[:, 1])  # [n, 4, 2]
        ang = np.arctan2(corners[..., 1] - oy, corners[..., 0] - ox)
        centre = np.arctan2(a[:, 3] - oy, a[:, 2] - ox)
        rel = wrap(ang - centre[:, None])
        lo, hi = rel.min(1), rel.max(1)  # own extent around own bearing
        occ = np.zeros(n, dtype=bool)
        for i in range(n):
            closer = np.nonzero(rng_m < rng_m[i] - 0.5)[0]
            if len(closer) == 0:
                continue
            # occluders' extents relative to object i's bearing
            r2 = wrap(ang[closer] - centre[i])
            jl, jh = r2.min(1), r2.max(1)
            wide = (jh - jl) < np.pi  # ignore degenerate wrap cases (the ego inside a box)
            jl, jh = jl[wide], jh[wide]
            if len(jl) == 0:
                continue
            a0, a1 = lo[i], hi[i]
            iv = sorted(zip(np.maximum(jl, a0), np.minimum(jh, a1)))
            cov, cur_lo, cur_hi = 0.0, None, None
            for l, h in iv:
                if h <= l:
                    continue
                if cur_hi is None or l > cur_hi:
                    if cur_hi is not None:
                        cov += cur_hi - cur_lo
                    cur_lo, cur_hi = l, h
                else:
                    cur_hi = max(cur_hi, h)
            if cur_hi is not None:
                cov += cur_hi - cur_lo
            occ[i] = cov >= self.config.occluded_fraction * max(a1 - a0, 1e-6)
        return occ
