"""Pictures: a PNG of a scene (map, agents, ego, route, planned trajectory and proposals) and an
animated GIF of a closed-loop run. matplotlib is imported only here, with the Agg backend."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .geometry import box_corners
from .mapindex import map_index
from .scenario import Scenario

LIGHT_COLOURS = {1: "#2ca02c", 2: "#ffbf00", 3: "#d62728"}
AGENT_COLOURS = {"vehicle": "#1f77b4", "bicycle": "#9467bd", "pedestrian": "#ff7f0e"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_map(ax, scn: Scenario, lights: dict | None, route: set):
    from matplotlib.patches import Polygon

    for a in scn.map.areas:
        ax.add_patch(Polygon(a.polygon, closed=True, fc="#d9d9d9" if a.kind != "parking" else "#cfcfe6", ec="none", zorder=0))
    for ln in scn.map.lanes:
        poly = np.concatenate([ln.left_boundary, ln.right_boundary[::-1]])
        ax.add_patch(Polygon(poly, closed=True, fc="#d9d9d9", ec="none", zorder=0))
    for c in scn.map.crosswalks:
        ax.add_patch(Polygon(c.polygon, closed=True, fc="none", ec="white", hatch="////", lw=0.0, zorder=1))
    for ln in scn.map.lanes:
        if not ln.is_intersection:
            for b in (ln.left_boundary, ln.right_boundary):
                ax.plot(b[:, 0], b[:, 1], color="white", lw=0.8, zorder=1)
        c = ln.centerline
        col = "#4daf4a" if ln.id in route else "#9a9a9a"
        ax.plot(c[:, 0], c[:, 1], color=col, lw=1.6 if ln.id in route else 0.5, ls="-" if ln.id in route else (0, (3, 3)), zorder=2,
                alpha=0.9 if ln.id in route else 0.7)
        if lights and ln.id in lights and lights[ln.id] in LIGHT_COLOURS:
            ax.plot(c[0, 0], c[0, 1], "o", ms=5, color=LIGHT_COLOURS[lights[ln.id]], zorder=6, mec="k", mew=0.5)
    for sl in scn.map.stop_lines:
        ax.plot(sl.points[:, 0], sl.points[:, 1], color="white", lw=2.0, zorder=2)


def _box(ax, x, y, h, length, width, fc, ec="k", z=4, alpha=1.0):
    from matplotlib.patches import Polygon

    c = box_corners(np.array([x]), np.array([y]), np.array([h]), length, width)[0]
    ax.add_patch(Polygon(c, closed=True, fc=fc, ec=ec, lw=0.6, zorder=z, alpha=alpha))
    # heading tick
    ax.plot([x, x + 0.5 * length * np.cos(h)], [y, y + 0.5 * length * np.sin(h)], color="k", lw=0.6, zorder=z + 0.1)


def draw(ax, scn: Scenario, step: int, agents=None, ego=None, plan=None, lights=None, radius: float = 60.0, ego_trace=None):
    """Draw one frame on ax. agents: rows (id, type, l, w, x, y, h, vx, vy); default = log at step."""
    from .sim import agent_rows_from_log

    if agents is None:
        agents = agent_rows_from_log(scn, step)
    if lights is None:
        lights = {tl.lane_id: int(tl.states[min(step, len(tl.states) - 1)]) for tl in scn.traffic_lights}
    if ego is None:
        if scn.expert is not None:
            e = scn.expert
            ego = (e.x[step], e.y[step], e.heading[step])
        else:
            ego = (scn.ego.x, scn.ego.y, scn.ego.heading)
    _draw_map(ax, scn, lights, set(scn.route))
    for o in scn.static_objects:
        _box(ax, o.x, o.y, o.heading, o.length, o.width, "#8c564b" if o.kind == "parked" else "#e377c2", z=3)
    for r in agents:
        _box(ax, r[4], r[5], r[6], r[2], r[3], AGENT_COLOURS.get(r[1], "#1f77b4"))
    if plan is not None:
        props = getattr(plan, "proposals", []) or []
        for p in props:
            ax.plot(p[:, 0], p[:, 1], color="#7f7f7f", lw=0.6, alpha=0.5, zorder=5)
        tr = np.asarray(getattr(plan, "trajectory", plan))
        ax.plot(tr[:, 0], tr[:, 1], color="#e41a1c", lw=2.0, zorder=7)
        ax.plot(tr[9::10, 0], tr[9::10, 1], "o", color="#e41a1c", ms=2.5, zorder=7)
    if ego_trace is not None:
        ax.plot(ego_trace[:, 0], ego_trace[:, 1], color="#e41a1c", lw=0.8, ls=":", zorder=6)
    _box(ax, ego[0], ego[1], ego[2], scn.ego_length, scn.ego_width, "#e41a1c", z=8)
    if scn.goal is not None:
        ax.plot(*scn.goal, "*", color="gold", ms=10, zorder=9)
    ax.set_xlim(ego[0] - radius, ego[0] + radius)
    ax.set_ylim(ego[1] - radius, ego[1] + radius)
    ax.set_aspect("equal")
    ax.set_facecolor("#7fa36b")
    ax.set_xticks([])
    ax.set_yticks([])


def render_scene(scn: Scenario, out: str | Path, step: int | None = None, agents=None, ego=None, plan=None, lights=None,
                 title: str | None = None, radius: float = 60.0, dpi: int = 110) -> Path:
    plt = _plt()
    step = scn.start_step if step is None else step
    fig, ax = plt.subplots(figsize=(7, 7))
    draw(ax, scn, step, agents=agents, ego=ego, plan=plan, lights=lights, radius=radius)
    ax.set_title(title or scn.id, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return Path(out)


def render_run_gif(scn: Scenario, res, out: str | Path, every: int = 2, radius: float = 50.0) -> Path:
    """Animated GIF of a closed-loop run (SimResult with recorded plans)."""
    from PIL import Image

    plt = _plt()
    log = res.log
    frames = []
    T = len(log.ego_x)
    for k in range(0, T, every):
        fig, ax = plt.subplots(figsize=(5, 5))
        agents = []
        for j, aid in enumerate(log.ids):
            if log.avalid[k, j]:
                agents.append((aid, log.kinds[j], log.al[j], log.aw[j], log.ax[k, j], log.ay[k, j], log.ah[k, j], 0.0, 0.0))
        plan = res.plans[k] if k < len(res.plans) else None
        draw(ax, scn, scn.start_step + k, agents=agents, ego=(log.ego_x[k], log.ego_y[k], log.ego_hd[k]), plan=plan, radius=radius,
             ego_trace=np.stack([log.ego_x[: k + 1], log.ego_y[: k + 1]], 1))
        ax.set_title(f"{scn.id}  t={k * log.dt:.1f}s  v={log.ego_v[k]:.1f} m/s", fontsize=8)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=80)
        plt.close(fig)
        buf.seek(0)
        frames.append(Image.open(buf).convert("P", palette=Image.ADAPTIVE))
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(100 * every), loop=0)
    return Path(out)
