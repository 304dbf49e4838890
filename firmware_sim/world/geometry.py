"""Geometry helpers: polylines, oriented boxes, angle wrapping. Pure numpy, vectorised."""
from __future__ import annotations

import numpy as np


def wrap(a):
    """Wrap angles to (-pi, pi]."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def arc_length(pts: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(d)])


def dedupe(pts: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > eps])
    return pts[keep]


def resample(pts: np.ndarray, step: float) -> np.ndarray:
    """Resample a polyline at (nearly) uniform arc-length spacing, keeping both ends."""
    pts = dedupe(np.asarray(pts, dtype=np.float64))
    s = arc_length(pts)
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def headings(pts: np.ndarray) -> np.ndarray:
    """Heading of each vertex (forward difference, last repeats)."""
    d = np.diff(pts, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def offset_polyline(pts: np.ndarray, off: float) -> np.ndarray:
    """Offset to the left by `off` metres (negative: right), using vertex normals."""
    h = headings(pts)
    # average the heading of the two adjacent segments at interior vertices
    if len(pts) > 2:
        d = np.diff(pts, axis=0)
        seg = np.arctan2(d[:, 1], d[:, 0])
        mid = seg[:-1] + wrap(seg[1:] - seg[:-1]) / 2
        h = np.concatenate([seg[:1], mid, seg[-1:]])
    n = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return pts + off * n


def box_corners(x, y, h, length, width) -> np.ndarray:
    """Corners [..., 4, 2] of oriented boxes (front-left, front-right, rear-right, rear-left)."""
    x, y, h = np.asarray(x, float), np.asarray(y, float), np.asarray(h, float)
    length = np.broadcast_to(np.asarray(length, float), x.shape)
    width = np.broadcast_to(np.asarray(width, float), x.shape)
    c, s = np.cos(h), np.sin(h)
    hl, hw = length / 2, width / 2
    lx = np.stack([hl, hl, -hl, -hl], axis=-1)
    ly = np.stack([hw, -hw, -hw, hw], axis=-1)
    cx = x[..., None] + lx * c[..., None] - ly * s[..., None]
    cy = y[..., None] + lx * s[..., None] + ly * c[..., None]
    return np.stack([cx, cy], axis=-1)


def boxes_overlap(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test for pairs of oriented boxes; all inputs broadcast together."""
    x1, y1, h1, l1, w1, x2, y2, h2, l2, w2 = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (x1, y1, h1, l1, w1, x2, y2, h2, l2, w2))
    )
    dx, dy = x2 - x1, y2 - y1
    c1, s1, c2, s2 = np.cos(h1), np.sin(h1), np.cos(h2), np.sin(h2)
    sep = np.zeros(dx.shape, dtype=bool)
    for ax, ay in ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2)):
        dist = np.abs(dx * ax + dy * ay)
        r1 = l1 / 2 * np.abs(c1 * ax + s1 * ay) + w1 / 2 * np.abs(-s1 * ax + c1 * ay)
        r2 = l2 / 2 * np.abs(c2 * ax + s2 * ay) + w2 / 2 * np.abs(-s2 * ax + c2 * ay)
        sep |= dist > r1 + r2
    return ~sep


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd ray casting, vectorised over points."""
    x, y = pts[:, 0][:, None], pts[:, 1][:, None]
    px, py = poly[:, 0][None, :], poly[:, 1][None, :]
    qx, qy = np.roll(px, -1, axis=1), np.roll(py, -1, axis=1)
    cond = (py > y) != (qy > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = px + (y - py) * (qx - px) / (qy - py)
    return (np.sum(cond & (x < xi), axis=1) % 2) == 1


def smoothstep5(u):
    """Quintic 0->1 with zero first and second derivative at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


def smoothstep5_d(u):
    u = np.clip(u, 0.0, 1.0)
    return 30.0 * u * u * (1.0 - u) ** 2
