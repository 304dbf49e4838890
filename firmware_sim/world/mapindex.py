"""Map queries built once per scenario: lane projection, drivable-area distance, lane paths,
route progress, intersection conflicts.

Drivable area = union of lane polygons (left boundary + reversed right boundary) and the extra
areas (intersection boxes). It is rasterised at RASTER_RES and turned into a Euclidean distance
field, so "how far outside the drivable area is this corner" is one bilinear lookup; that keeps
the expert (thousands of corner checks per cycle) and the metric on the same definition.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageDraw
from scipy.ndimage import distance_transform_edt

from .geometry import arc_length, headings, resample, wrap
from .scenario import MapData, Scenario

RASTER_RES = 0.2  # [m] per cell: distance error < 0.1 m, well inside the 0.3 m threshold
PATH_DS = 1.0  # [m] spacing of lane paths
DEFAULT_LIMIT = 13.9  # [m/s] when a lane has no speed limit (50 km/h)
LAT_ACCEL_COMFORT = 2.0  # [m/s^2] curve speed for agents and the expert's speed cap
CONFLICT_DIST = 2.2  # [m] connector centerlines closer than this conflict


@dataclass
class Path:
    """A lane sequence resampled at PATH_DS: what agents and the expert drive along."""

    lane_ids: tuple[int, ...]
    xy: np.ndarray  # [K, 2]
    hd: np.ndarray  # [K]
    kappa: np.ndarray  # [K] 1/m
    lim: np.ndarray  # [K] m/s speed limit
    vmax: np.ndarray  # [K] m/s: limit, curve speed and braking into both, whichever is lower
    lane: np.ndarray  # [K] lane id per point
    lane_start: dict[int, float]  # lane id -> s where it starts on this path
    connectors: list[tuple[int, float, float]]  # (lane id, s entry, s exit) of intersection lanes
    dead_end: bool  # the last lane physically ends (lane drop), it does not leave the map

    @property
    def length(self) -> float:
        return float((len(self.xy) - 1) * PATH_DS)

    def at(self, s):
        """(x, y, heading, kappa) at arc length s (clipped), linear interpolation."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        f = s / PATH_DS
        i = np.minimum(f.astype(np.int64), len(self.xy) - 2)
        u = f - i
        xy = self.xy[i] * (1 - u)[..., None] + self.xy[i + 1] * u[..., None]
        hd = self.hd[i] + wrap(self.hd[i + 1] - self.hd[i]) * u
        return xy, hd, self.kappa[i]

    def project(self, pts: np.ndarray, s_hint: float | None = None, window: float = 60.0):
        """(s, d) of points; with s_hint only [s_hint-window/4, s_hint+window] is searched."""
        pts = np.atleast_2d(pts)
        if s_hint is None:
            lo, hi = 0, len(self.xy)
        else:
            lo = max(0, int((s_hint - window / 4) / PATH_DS))
            hi = min(len(self.xy), int((s_hint + window) / PATH_DS) + 2)
            # a hint past either end (an ego that drove off the end of its path) still searches
            # the nearest end's points: the projection then lies beyond it, never an empty search
            lo = min(lo, len(self.xy) - 1)
            hi = max(hi, lo + 1)
        q = self.xy[lo:hi]
        d2 = ((pts[:, None, :] - q[None, :, :]) ** 2).sum(-1)
        k = np.argmin(d2, axis=1)
        rel = pts - q[k]
        h = self.hd[lo + k]
        c, sn = np.cos(h), np.sin(h)
        s = (lo + k) * PATH_DS + rel[:, 0] * c + rel[:, 1] * sn
        d = -rel[:, 0] * sn + rel[:, 1] * c
        return s, d


@dataclass
class RouteInfo:
    lane_ids: list[int]
    offset: dict[int, float]  # corridor lane -> route arc length where it starts
    corridor: set[int]
    length: float


class MapIndex:
    def __init__(self, m: MapData):
        self.map = m
        self.lanes = m.lane_by_id()
        self._paths: dict[tuple[int, ...], Path] = {}
        # per-lane resampled centerline, headings and half widths
        self.lane_xy: dict[int, np.ndarray] = {}
        self.lane_s: dict[int, np.ndarray] = {}
        self.lane_hw: dict[int, np.ndarray] = {}
        seg_a, seg_b, seg_lane, seg_s0, seg_hw = [], [], [], [], []
        for ln in m.lanes:
            c = resample(ln.centerline, PATH_DS)
            s = arc_length(c)
            hw = 0.5 * (self._side_dist(c, ln.left_boundary) + self._side_dist(c, ln.right_boundary))
            self.lane_xy[ln.id], self.lane_s[ln.id], self.lane_hw[ln.id] = c, s, hw
            seg_a.append(c[:-1])
            seg_b.append(c[1:])
            seg_lane.append(np.full(len(c) - 1, ln.id))
            seg_s0.append(s[:-1])
            seg_hw.append(hw[:-1])
        self.seg_a = np.concatenate(seg_a)
        self.seg_b = np.concatenate(seg_b)
        self.seg_lane = np.concatenate(seg_lane)
        self.seg_s0 = np.concatenate(seg_s0)
        self.seg_hw = np.concatenate(seg_hw)
        d = self.seg_b - self.seg_a
        self.seg_len = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        self.seg_dir = d / self.seg_len[:, None]
        self.seg_hd = np.arctan2(self.seg_dir[:, 1], self.seg_dir[:, 0])
        self._build_raster()
        allpts = np.concatenate([self.lane_xy[i] for i in self.lane_xy])
        self.bbox = (allpts.min(0), allpts.max(0))
        # a lane physically ends (lane drop, end of an acceleration lane) when it has no
        # successor but a same-direction neighbour goes on; a lane without successors whose
        # neighbours also stop just leaves the map
        self.dead_end = {}
        for ln in m.lanes:
            dead = False
            if not ln.successors:
                for side in ("left_neighbor", "right_neighbor"):
                    cur = ln
                    for _ in range(6):
                        nb = getattr(cur, side)
                        if nb is None:
                            break
                        cur = self.lanes[nb]
                        if cur.successors:
                            dead = True
                            break
            self.dead_end[ln.id] = dead
        self.conflicts = self._conflicts()

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def _side_dist(c: np.ndarray, b: np.ndarray) -> np.ndarray:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(resample(b, 0.5)).query(c)
        return d

    def _build_raster(self) -> None:
        polys = []
        for ln in self.map.lanes:
            polys.append(np.concatenate([ln.left_boundary, ln.right_boundary[::-1]]))
        for a in self.map.areas:
            polys.append(a.polygon)
        allp = np.concatenate(polys)
        margin = 12.0  # [m] so distances just outside the map are still resolved
        self.r_origin = allp.min(0) - margin
        size = np.ceil((allp.max(0) + margin - self.r_origin) / RASTER_RES).astype(int) + 1
        img = Image.new("1", (int(size[0]), int(size[1])), 0)
        draw = ImageDraw.Draw(img)
        for p in polys:
            q = (p - self.r_origin) / RASTER_RES
            draw.polygon([tuple(v) for v in q], fill=1, outline=1)
        mask = np.asarray(img, dtype=bool)  # [rows=y, cols=x]
        # distance from each off-road cell centre to the nearest drivable cell centre [m]; 0 on
        # the road. PIL fills the cells the polygon edge touches, so the outermost drivable
        # centres lie about on the edge and this is the distance to the edge (+-0.1 m).
        self.r_dist = _tiled_distance(mask)
        self.r_dist[mask] = 0.0
        self.r_mask = mask

    def _conflicts(self) -> dict[int, list[tuple[int, float, float, float]]]:
        """connector -> [(other connector, s on me, s on other, s on other where it is clear)]."""
        conn = [ln for ln in self.map.lanes if ln.is_intersection]
        out: dict[int, list[tuple[int, float, float]]] = {ln.id: [] for ln in conn}
        for i, a in enumerate(conn):
            for b in conn[i + 1 :]:
                if set(a.predecessors) & set(b.predecessors):
                    continue  # they diverge from one lane: car following handles that
                pa, pb = self.lane_xy[a.id], self.lane_xy[b.id]
                d2 = ((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)
                close = d2 < CONFLICT_DIST**2
                if close.any():
                    # the conflict starts where the centerlines first come close (merging lanes
                    # converge long before they meet); a merge is cleared only at its end
                    ia = int(np.argmax(close.any(1)))
                    ib = int(np.argmax(close.any(0)))
                    sa, sb = float(self.lane_s[a.id][ia]), float(self.lane_s[b.id][ib])
                    merge = bool(set(a.successors) & set(b.successors))
                    clear_a = float(self.lane_s[a.id][-1]) if merge else sa + 1.5
                    clear_b = float(self.lane_s[b.id][-1]) if merge else sb + 1.5
                    out[a.id].append((b.id, sa, sb, clear_b))
                    out[b.id].append((a.id, sb, sa, clear_a))
        return out

    # ------------------------------------------------------------------ queries
    def offroad(self, pts: np.ndarray) -> np.ndarray:
        """[m] distance outside the drivable area (0 inside), bilinear, any leading shape."""
        pts = np.asarray(pts, dtype=np.float64)
        sh = pts.shape[:-1]
        q = (pts.reshape(-1, 2) - self.r_origin) / RASTER_RES
        h, w = self.r_dist.shape
        x = np.clip(q[:, 0], 0, w - 1.001)
        y = np.clip(q[:, 1], 0, h - 1.001)
        x0, y0 = x.astype(np.int64), y.astype(np.int64)
        fx, fy = x - x0, y - y0
        D = self.r_dist
        v = (
            D[y0, x0] * (1 - fx) * (1 - fy)
            + D[y0, x0 + 1] * fx * (1 - fy)
            + D[y0 + 1, x0] * (1 - fx) * fy
            + D[y0 + 1, x0 + 1] * fx * fy
        )
        outside = (q[:, 0] < 0) | (q[:, 1] < 0) | (q[:, 0] > w - 1) | (q[:, 1] > h - 1)
        v = np.where(outside, 99.0, v)
        return v.reshape(sh)

    def _tree(self):
        t = getattr(self, "_kd", None)
        if t is None:
            from scipy.spatial import cKDTree

            V, lid, sv, hv, wv = [], [], [], [], []
            for ln in self.map.lanes:
                c = self.lane_xy[ln.id]
                V.append(c)
                lid.append(np.full(len(c), ln.id))
                sv.append(self.lane_s[ln.id])
                hv.append(headings(c))
                wv.append(self.lane_hw[ln.id])
            self._kv = np.concatenate(V)
            self._klane = np.concatenate(lid)
            self._ks = np.concatenate(sv)
            self._kh = np.concatenate(hv)
            self._kw = np.concatenate(wv)
            self._klen = np.array([self.lane_s[int(l)][-1] for l in self._klane])
            t = self._kd = cKDTree(self._kv)
        return t

    def project(self, pts: np.ndarray, hd: np.ndarray | None = None, k: int = 24):
        """Nearest lane per point: (lane id, s in lane, signed lateral d, lane heading, half
        width). With hd, lanes whose direction disagrees by > 90 deg are penalised, so a car on
        a two-way road matches its own direction of travel. KD-tree over 1 m lane vertices."""
        pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
        tree = self._tree()
        k = min(k, len(self._kv))
        dist, idx = tree.query(pts, k=k)
        dist, idx = dist.reshape(len(pts), k), idx.reshape(len(pts), k)
        cost = dist
        if hd is not None:
            dh = np.abs(wrap(np.asarray(hd, dtype=float)[:, None] - self._kh[idx]))
            cost = dist + 4.0 * (dh > np.pi / 2) + 1.0 * dh
        j = np.argmin(cost, axis=1)
        v = idx[np.arange(len(pts)), j]
        rel = pts - self._kv[v]
        h = self._kh[v]
        c, sn = np.cos(h), np.sin(h)
        s = np.clip(self._ks[v] + rel[:, 0] * c + rel[:, 1] * sn, 0.0, self._klen[v])
        d = -rel[:, 0] * sn + rel[:, 1] * c
        return self._klane[v].astype(np.int64), s, d, h, self._kw[v]

    def project_exact(self, pts: np.ndarray, hd: np.ndarray | None = None, chunk: int = 256):
        """Like project, against every lane segment (slow; for checks)."""
        pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
        n = len(pts)
        out_lane = np.empty(n, dtype=np.int64)
        out_s = np.empty(n)
        out_d = np.empty(n)
        out_h = np.empty(n)
        out_hw = np.empty(n)
        for i0 in range(0, n, chunk):
            p = pts[i0 : i0 + chunk]
            rel = p[:, None, :] - self.seg_a[None]
            t = np.clip((rel * self.seg_dir[None]).sum(-1), 0.0, self.seg_len[None])
            foot = self.seg_a[None] + t[..., None] * self.seg_dir[None]
            dist = np.linalg.norm(p[:, None, :] - foot, axis=-1)
            cost = dist
            if hd is not None:
                dh = np.abs(wrap(np.asarray(hd)[i0 : i0 + chunk, None] - self.seg_hd[None]))
                cost = dist + 4.0 * (dh > np.pi / 2) + 1.0 * dh
            k = np.argmin(cost, axis=1)
            r = np.arange(len(p))
            out_lane[i0 : i0 + chunk] = self.seg_lane[k]
            out_s[i0 : i0 + chunk] = self.seg_s0[k] + t[r, k]
            cross = self.seg_dir[k, 0] * rel[r, k, 1] - self.seg_dir[k, 1] * rel[r, k, 0]
            out_d[i0 : i0 + chunk] = cross
            out_h[i0 : i0 + chunk] = self.seg_hd[k]
            out_hw[i0 : i0 + chunk] = self.seg_hw[k]
        return out_lane, out_s, out_d, out_h, out_hw

    def lanes_near(self, pts: np.ndarray, radius: float = 6.0) -> list[set[int]]:
        """Lane ids whose centerline passes within radius of each point."""
        pts = np.atleast_2d(pts)
        rel = pts[:, None, :] - self.seg_a[None]
        t = np.clip((rel * self.seg_dir[None]).sum(-1), 0.0, self.seg_len[None])
        foot = self.seg_a[None] + t[..., None] * self.seg_dir[None]
        dist = np.linalg.norm(pts[:, None, :] - foot, axis=-1)
        return [set(self.seg_lane[row < radius].tolist()) for row in dist]

    def lanes_containing(self, pts: np.ndarray, margin: float = 0.0) -> list[list[tuple[int, float, float]]]:
        """For each point: [(lane id, lane heading, |d| - half width)] of lanes that contain it."""
        pts = np.atleast_2d(pts)
        rel = pts[:, None, :] - self.seg_a[None]
        traw = (rel * self.seg_dir[None]).sum(-1)
        t = np.clip(traw, 0.0, self.seg_len[None])
        foot = self.seg_a[None] + t[..., None] * self.seg_dir[None]
        dist = np.linalg.norm(pts[:, None, :] - foot, axis=-1)
        inside = dist <= self.seg_hw[None] + margin
        res = []
        for i in range(len(pts)):
            ks = np.nonzero(inside[i])[0]
            best: dict[int, tuple[int, float, float]] = {}
            for k in ks:
                lid = int(self.seg_lane[k])
                v = (lid, float(self.seg_hd[k]), float(dist[i, k] - self.seg_hw[k]))
                if lid not in best or v[2] < best[lid][2]:
                    best[lid] = v
            res.append(list(best.values()))
        return res

    # ------------------------------------------------------------------ paths
    def next_lane(self, lane_id: int, prefer: set[int] | None = None, rng: np.random.Generator | None = None) -> int | None:
        succ = self.lanes[lane_id].successors
        if not succ:
            return None
        if prefer:
            for s in succ:
                if s in prefer:
                    return s
        if rng is not None:
            return int(succ[rng.integers(len(succ))])
        for s in succ:
            if self.lanes[s].turn == "straight":
                return s
        return succ[0]

    def extend(self, lane_ids: list[int], min_length: float, prefer: set[int] | None = None, rng=None) -> list[int]:
        ids = list(lane_ids)
        total = sum(self.lane_s[i][-1] for i in ids)
        while total < min_length:
            nxt = self.next_lane(ids[-1], prefer, rng)
            if nxt is None or nxt in ids:
                break
            ids.append(nxt)
            total += self.lane_s[nxt][-1]
        return ids

    def path(self, lane_ids) -> Path:
        key = tuple(int(i) for i in lane_ids)
        p = self._paths.get(key)
        if p is not None:
            return p
        pts, lane_of, starts, conns = [], [], {}, []
        s_acc = 0.0
        for lid in key:
            c = self.lane_xy[lid]
            if pts:
                c = c[1:] if np.linalg.norm(c[0] - pts[-1][-1]) < 0.5 else c
            starts[lid] = s_acc
            seg_len = float(arc_length(c)[-1]) + (float(np.linalg.norm(c[0] - pts[-1][-1])) if pts else 0.0)
            if self.lanes[lid].is_intersection:
                conns.append((lid, s_acc, s_acc + seg_len))
            s_acc += seg_len
            pts.append(c)
            lane_of.append(np.full(len(c), lid))
        allp = np.concatenate(pts)
        lane_all = np.concatenate(lane_of)
        s_raw = arc_length(allp)
        xy = resample(allp, PATH_DS)
        n = len(xy)
        # make spacing exactly PATH_DS (last point may be closer): extend along final heading
        s_new = np.arange(n) * PATH_DS
        x = np.interp(s_new, arc_length(xy), xy[:, 0])
        y = np.interp(s_new, arc_length(xy), xy[:, 1])
        if s_new[-1] > s_raw[-1]:
            h_end = np.arctan2(allp[-1, 1] - allp[-2, 1], allp[-1, 0] - allp[-2, 0])
            over = s_new > s_raw[-1]
            x[over] = allp[-1, 0] + (s_new[over] - s_raw[-1]) * np.cos(h_end)
            y[over] = allp[-1, 1] + (s_new[over] - s_raw[-1]) * np.sin(h_end)
        xy = np.stack([x, y], axis=1)
        hd = headings(xy)
        # smooth heading a little so curvature is not dominated by vertex noise
        kap = np.gradient(np.unwrap(hd)) / PATH_DS
        kap = np.convolve(np.pad(kap, 2, mode="edge"), np.ones(5) / 5, mode="valid")
        idx = np.clip(np.searchsorted(s_raw, s_new, side="right") - 1, 0, len(lane_all) - 1)
        lane = lane_all[idx]
        lim = np.array([self.lanes[int(l)].speed_limit or DEFAULT_LIMIT for l in lane])
        vcurve = np.sqrt(LAT_ACCEL_COMFORT / np.maximum(np.abs(kap), 1e-4))
        vmax = np.minimum(lim, vcurve)
        # backward pass: be able to slow to the next point's cap at a gentle 1.5 m/s^2
        for k in range(n - 2, -1, -1):
            vmax[k] = min(vmax[k], np.sqrt(vmax[k + 1] ** 2 + 2 * 1.5 * PATH_DS))
        p = Path(
            lane_ids=key,
            xy=xy,
            hd=hd,
            kappa=kap,
            lim=lim,
            vmax=vmax,
            lane=lane,
            lane_start=starts,
            connectors=conns,
            dead_end=bool(self.dead_end[key[-1]]),
        )
        if len(self._paths) > 4000:
            self._paths.clear()
        self._paths[key] = p
        return p

    # ------------------------------------------------------------------ route
    def route_info(self, route: list[int]) -> RouteInfo:
        off: dict[int, float] = {}
        acc = 0.0
        for lid in route:
            off[lid] = acc
            acc += float(self.lane_s[lid][-1])
        corridor = set(route)
        # same-direction neighbours of route lanes count as on-route (lane changes are allowed)
        for lid in route:
            for side in ("left_neighbor", "right_neighbor"):
                cur = lid
                for _ in range(4):
                    nb = getattr(self.lanes[cur], side)
                    if nb is None:
                        break
                    if nb not in off:
                        off[nb] = off[lid]
                        corridor.add(nb)
                    cur = nb
        return RouteInfo(lane_ids=list(route), offset=off, corridor=corridor, length=acc)

    def route_progress(self, ri: RouteInfo, pts: np.ndarray, hd: np.ndarray | None = None, last: float | None = None):
        """Arc length along the route of each point (nearest corridor lane)."""
        pts = np.atleast_2d(pts)
        sel = np.isin(self.seg_lane, list(ri.corridor))
        a, dvec, ln, s0, L, shd = self.seg_a[sel], self.seg_dir[sel], self.seg_lane[sel], self.seg_s0[sel], self.seg_len[sel], self.seg_hd[sel]
        offs = np.array([ri.offset[int(i)] for i in ln])
        out = np.empty(len(pts))
        for i0 in range(0, len(pts), 256):
            p = pts[i0 : i0 + 256]
            rel = p[:, None, :] - a[None]
            t = np.clip((rel * dvec[None]).sum(-1), 0.0, L[None])
            foot = a[None] + t[..., None] * dvec[None]
            cost = np.linalg.norm(p[:, None, :] - foot, axis=-1)
            if hd is not None:
                cost = cost + 4.0 * (np.abs(wrap(np.asarray(hd)[i0 : i0 + 256, None] - shd[None])) > np.pi / 2)
            k = np.argmin(cost, axis=1)
            out[i0 : i0 + 256] = offs[k] + s0[k] + t[np.arange(len(p)), k]
        return out


DIST_SATURATION = 3.2  # [m] distances beyond this are reported as this (only "far" matters)


def _tiled_distance(mask: np.ndarray, tile: int = 256) -> np.ndarray:
    """Euclidean distance [m] from off-road cells to the drivable area, saturated at
    DIST_SATURATION. Computed per tile with a margin of the saturation distance, skipping tiles
    that are all road or have no road within the margin: maps are mostly empty space."""
    m = int(np.ceil(DIST_SATURATION / RASTER_RES))
    H, W = mask.shape
    out = np.full((H, W), DIST_SATURATION, dtype=np.float32)
    for y0 in range(0, H, tile):
        for x0 in range(0, W, tile):
            y1, x1 = min(H, y0 + tile), min(W, x0 + tile)
            ya, xa, yb, xb = max(0, y0 - m), max(0, x0 - m), min(H, y1 + m), min(W, x1 + m)
            sub = mask[ya:yb, xa:xb]
            if not sub.any():
                continue
            if sub[y0 - ya : y0 - ya + (y1 - y0), x0 - xa : x0 - xa + (x1 - x0)].all():
                out[y0:y1, x0:x1] = 0.0
                continue
            d = distance_transform_edt(~sub, sampling=RASTER_RES)
            out[y0:y1, x0:x1] = np.minimum(d[y0 - ya : y0 - ya + (y1 - y0), x0 - xa : x0 - xa + (x1 - x0)], DIST_SATURATION)
    return out


def map_index(scn: Scenario) -> MapIndex:
    """Cached MapIndex of a scenario (built on first use)."""
    mi = getattr(scn, "_map_index", None)
    if mi is None:
        mi = MapIndex(scn.map)
        object.__setattr__(scn, "_map_index", mi)
    return mi
