"""`report.html` of a rig run: scores, pictures, latency and the ECU's view, from the artefacts.

Inputs per scenario run (a directory written by `lap-rig`, see cli.py):
    bus.log               candump of the whole bus (the independent record)
    scenario.json.gz      the scenario as run (map, route, ego start)
    world.json            the world's score (`lap-sim run --json`), when the world wrote one
    watchdog/report.json  lap-vehicle's latency watchdog, when the planner ran
    logs/*.log            every process's output
    run.json              the rig's own record: outcome, crashes, sender counts

Everything about the vehicle and the ECU in the report is decoded from bus.log; the score is the
world's; latency is the watchdog's. Pictures are PNG/GIF files next to the report (matplotlib,
Agg), so the report opens in any browser without a server.
"""
from __future__ import annotations

import html
import io
import json
from pathlib import Path

import numpy as np

from .buslog import BusLog, COMFORT_BOUNDS

SCORE_KEYS = ("score", "collision", "drivable", "direction", "progress", "ttc", "speed", "comfort", "red_light_entries")
# Column titles: the first three are nuPlan multipliers (1 = compliant), then weighted scores, and
# the red lights run, which is reported beside the score, not in it.
SCORE_TITLES = ("score", "no at-fault collision ×", "drivable ×", "direction ×", "progress", "TTC", "speed limit",
                "comfort", "red lights run")
ANIMATION_FPS = 5  # [frames/s] of the GIF; the bus log is sampled at this rate of log time


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------- analysis per run
def analyse_run(run_dir: Path) -> dict:
    """Everything the report shows about one run, as JSON-able data (also written to analysis.json)."""
    run_dir = Path(run_dir)
    out: dict = {"id": run_dir.name, "run": _read_json(run_dir / "run.json") or {},
                 "world": _read_json(run_dir / "world.json"),
                 "watchdog": _read_json(run_dir / "watchdog" / "report.json")}
    if (run_dir / "bus.log").exists():
        log = BusLog.load(run_dir / "bus.log")
        if out["run"].get("mode") == "lock-step":
            # a lock-step log's times are the hub's relay times; motion and comfort need simulated time
            log = log.on_ecu_clock()
        out["bus"] = log.summary()
        comfort = log.comfort()
        out["comfort_from_bus"] = {"ok": comfort.ok, "checks": comfort.checks, "worst": comfort.worst,
                                   "samples_10hz": comfort.samples}
        k = log.kinematics()
        out["motion"] = {"max_speed_mps": float(k["speed"].max()) if len(k["speed"]) else None,
                         "min_accel_mps2": float(k["accel"].min()) if len(k["accel"]) else None,
                         "max_accel_mps2": float(k["accel"].max()) if len(k["accel"]) else None}
        out["_log"] = log
        out["data_check"] = data_check(log, out["run"].get("sender_counts") or {})
    (run_dir / "analysis.json").write_text(json.dumps({k: v for k, v in out.items() if k != "_log"},
                                                      indent=2, default=float))
    return out


ECU_MESSAGES = ("VEHICLE_STATE", "VEHICLE_DYNAMICS", "EGO_POSE", "ECU_STATUS", "ECU_DIAG")


def data_check(log: BusLog, counts: dict) -> dict:
    """Did the candump get every frame? Against the hub's intake count and the ECU's TX count."""
    by_name = log.counts_by_name()
    ecu_logged = sum(by_name.get(n, 0) for n in ECU_MESSAGES)
    checks = {}
    if counts.get("hub_frames_in") is not None:
        checks["hub"] = {"logged": len(log), "hub_frames_in": counts["hub_frames_in"],
                         "hub_dropped": counts.get("hub_dropped"),
                         "ok": len(log) == counts["hub_frames_in"] and counts.get("hub_dropped") == 0}
    ecu = counts.get("ecu") or {}
    if "tx" in ecu:
        checks["ecu"] = {"logged": ecu_logged, "tx": ecu["tx"], "ok": ecu_logged == ecu["tx"]}
    checks["ok"] = bool(checks) and all(c["ok"] for c in checks.values() if isinstance(c, dict))
    return checks


# ---------------------------------------------------------------------------- pictures
def plot_motion(log: BusLog, path: Path) -> Path:
    """Speed, acceleration and yaw rate from the bus, with the ECU state as background bands."""
    plt = _plt()
    k = log.kinematics()
    t0 = log.t0
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), dpi=90, sharex=True)
    axes[0].plot(k["t"] - t0, k["speed"], lw=1.0)
    axes[0].set_ylabel("speed [m/s]")
    axes[1].plot(k["t"] - t0, k["accel"], lw=1.0)
    axes[1].axhline(COMFORT_BOUNDS["lon_accel_min"], color="#cc3311", ls=":", lw=0.8)
    axes[1].axhline(COMFORT_BOUNDS["lon_accel_max"], color="#cc3311", ls=":", lw=0.8)
    axes[1].set_ylabel("accel [m/s²]")
    axes[2].plot(k["t_dyn"] - t0, k["yaw_rate"], lw=1.0)
    axes[2].set_ylabel("yaw rate [rad/s]")
    axes[2].set_xlabel("bus time [s]")
    colours = {"STANDBY": "#dddddd", "ENGAGED": "#c6e5c6", "SAFE_STOP": "#f5c2c2", "FAULT": "#e08080", "INIT": "#ffffff"}
    timeline = log.ecu_timeline()
    end = log.frames[-1].t if log.frames else t0
    for i, change in enumerate(timeline):
        stop = timeline[i + 1].t if i + 1 < len(timeline) else end
        for ax in axes:
            ax.axvspan(change.t - t0, stop - t0, color=colours.get(change.state, "#ffffff"), zorder=0, lw=0)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours.values()]
    axes[0].legend(handles, list(colours), fontsize=7, ncol=5, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_latency(watchdog: dict, path: Path) -> Path:
    """p50 / p99 / max per planning stage [ms] from the watchdog's report.json, and the budget."""
    plt = _plt()
    stages = watchdog.get("stages", {})
    if watchdog.get("mode") == "lock-step":
        # simulated stage times are all zero: show what the work cost in wall time instead
        stages = {"inference (wall)": watchdog.get("wall_inference", {}), "cycle (wall)": watchdog.get("wall_cycle", {})}
    names = list(stages)
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=90)
    x = np.arange(len(names))
    for offset, key, colour in ((-0.25, "p50_ms", "#4477aa"), (0.0, "p99_ms", "#ee7733"), (0.25, "max_ms", "#cc3311")):
        ax.bar(x + offset, [stages[n].get(key, 0.0) for n in names], width=0.25, color=colour, label=key[:-3])
    if "budget_ms" in watchdog:
        ax.axhline(watchdog["budget_ms"], color="k", ls="--", lw=1, label=f"budget {watchdog['budget_ms']:.0f} ms")
    ax.set_xticks(x, names, rotation=20, fontsize=8)
    ax.set_ylabel("ms")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def object_frames(log: BusLog) -> list[tuple[float, list[tuple]]]:
    """Sensor object cycles from the bus, in the map frame: [(t, [(id, class, l, w, x, y, h)])].

    Objects arrive in the ego frame (x forward, y left, DBC); each cycle is moved to the map frame
    with the latest EGO_POSE before its header, the pose a sensor on the bus had at that time.
    """
    tp, px, py, ph = log.ego_path()
    classes = {0: "vehicle", 1: "vehicle", 2: "pedestrian", 3: "bicycle", 4: "static"}
    cycles: list[tuple[float, list[tuple]]] = []
    general: dict[int, dict] = {}
    current: tuple[float, list] | None = None
    for f in log.frames:
        if f.values is None or not f.status.usable:
            continue
        if f.name == "OBJECT_LIST_HEADER":
            current = (f.t, [])
            cycles.append(current)
            general = {}
        elif f.name == "OBJECT_GENERAL" and current is not None:
            general[int(f.values["OBJ_ID"])] = f.values
        elif f.name == "OBJECT_EXTENDED" and current is not None and len(tp):
            g = general.get(int(f.values["OBJ_ID"]))
            if g is None:
                continue
            i = max(0, int(np.searchsorted(tp, current[0], side="right")) - 1)
            c, s = np.cos(ph[i]), np.sin(ph[i])
            x = px[i] + c * g["X"] - s * g["Y"]
            y = py[i] + s * g["X"] + c * g["Y"]
            current[1].append((int(g["OBJ_ID"]), classes.get(int(f.values["CLASS"]), "vehicle"), f.values["LENGTH"],
                               f.values["WIDTH"], x, y, ph[i] + f.values["HEADING"]))
    return cycles


def animate_run(log: BusLog, scenario_path: Path, path: Path, fps: int = ANIMATION_FPS) -> Path | None:
    """GIF of the run as the bus saw it: map and route, the ego from EGO_POSE with its trace, and
    the sensor's objects. The world's own `draw` does the map. None when the world's renderer or
    the scenario cannot be loaded, or there is no pose on the bus."""
    try:
        from PIL import Image

        from firmware_sim.world.render import draw
        from firmware_sim.world.scenario import load_scenario
    except ImportError:
        return None
    scn = load_scenario(scenario_path)
    tp, px, py, ph = log.ego_path()
    if len(tp) < 2:
        return None
    cycles = object_frames(log)
    tc = np.array([c[0] for c in cycles]) if cycles else np.zeros(0)
    kt, kv = log.series("VEHICLE_STATE", "SPEED")
    from matplotlib.patches import Polygon

    plt = _plt()
    frames = []
    fig, ax = plt.subplots(figsize=(5, 5), dpi=70)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.02, top=0.94)
    static: set = set()
    lights_drawn = None
    for t in np.arange(tp[0], tp[-1], 1.0 / fps):
        i = min(int(np.searchsorted(tp, t)), len(tp) - 1)
        step = min(scn.num_steps - 1, scn.start_step + int(round((t - tp[0]) / scn.dt)))
        lights = tuple(int(tl.states[min(step, len(tl.states) - 1)]) for tl in scn.traffic_lights)
        if lights != lights_drawn:
            # The map (the slow part) is drawn by the world's renderer only when a light changes;
            # its ego box (zorder 8) is removed, the moving things are drawn per frame below.
            ax.clear()
            draw(ax, scn, step, agents=[], ego=(px[i], py[i], ph[i]), radius=45.0)
            for artist in [*ax.patches, *ax.lines]:
                if artist.get_zorder() >= 8 and artist.get_zorder() < 9:
                    artist.remove()
            static = {*ax.patches, *ax.lines, *ax.collections}
            lights_drawn = lights
        for artist in [*ax.patches, *ax.lines, *ax.collections]:
            if artist not in static:
                artist.remove()
        if len(tc):
            j = max(0, int(np.searchsorted(tc, t)) - 1)
            for _, kind, length, width, x, y, h in cycles[j][1]:
                ax.add_patch(Polygon(_corners(x, y, h, length, width), closed=True, fc=AGENT_COLOURS.get(kind, "#1f77b4"),
                                     ec="k", lw=0.6, zorder=4))
        ax.plot(px[: i + 1], py[: i + 1], color="#e41a1c", lw=0.8, ls=":", zorder=6)
        ax.add_patch(Polygon(_corners(px[i], py[i], ph[i], scn.ego_length, scn.ego_width), closed=True, fc="#e41a1c",
                             ec="k", lw=0.6, zorder=8))
        ax.set_xlim(px[i] - 45.0, px[i] + 45.0)
        ax.set_ylim(py[i] - 45.0, py[i] + 45.0)
        v = kv[min(int(np.searchsorted(kt, t)), len(kv) - 1)] if len(kv) else 0.0
        ax.set_title(f"{scn.id}  t={t - tp[0]:.1f} s  v={v:.1f} m/s (bus)", fontsize=8)
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png")
        buffer.seek(0)
        frames.append(Image.open(buffer).convert("P", palette=Image.ADAPTIVE))
    plt.close(fig)
    if not frames:
        return None
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return path


AGENT_COLOURS = {"vehicle": "#1f77b4", "bicycle": "#9467bd", "pedestrian": "#ff7f0e", "static": "#e377c2"}


def _corners(x: float, y: float, h: float, length: float, width: float) -> np.ndarray:
    """The 4 corners [m] of a box centred at (x, y) with heading h [rad], map frame."""
    c, s = np.cos(h), np.sin(h)
    half = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * (length, width)
    return np.stack([x + c * half[:, 0] - s * half[:, 1], y + s * half[:, 0] + c * half[:, 1]], 1)


# ---------------------------------------------------------------------------- HTML
def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.3f}"
    return "" if value is None else str(value)


def _world_row(world: dict | None) -> list:
    if not world:
        return ["n/a"] * len(SCORE_KEYS)
    scored = world.get("scenarios", [world])[0] if isinstance(world.get("scenarios"), list) else world
    return [scored.get(k) for k in SCORE_KEYS]


def write_report(report_dir: Path, run_dirs: list[Path], header: dict) -> Path:
    """Write report_dir/report.html (and pictures) for the given scenario runs."""
    report_dir = Path(report_dir)
    runs = [analyse_run(d) for d in run_dirs]
    score_rows, scores = [], []
    sections = []
    for run_dir, r in zip(run_dirs, runs):
        run_dir = Path(run_dir)
        rel = run_dir.relative_to(report_dir).as_posix() if run_dir.is_relative_to(report_dir) else run_dir.as_posix()
        world_row = _world_row(r["world"])
        interrupted = bool((r["world"] or {}).get("interrupted"))
        if isinstance(world_row[0], (int, float)) and not interrupted:
            # A run stopped early is shown with its partial score but not averaged: the score of
            # the first seconds of a scenario is not the scenario's.
            scores.append(float(world_row[0]))
        if interrupted and isinstance(world_row[0], (int, float)):
            w = r["world"]
            world_row[0] = f"partial {world_row[0]:.3f} ({w.get('steps', '?')}/{w.get('steps_planned', '?')} steps)"
        bus = r.get("bus", {})
        timeline = bus.get("ecu_timeline", [])
        final = f"{timeline[-1]['state']} ({timeline[-1]['reason']})" if timeline else "n/a"
        comfort = r.get("comfort_from_bus", {})
        score_rows.append([r["id"], r["run"].get("outcome", "?"), *world_row,
                           "yes" if comfort.get("ok") else "no", final])
        parts = [f"<h2 id='{html.escape(r['id'])}'>{html.escape(r['id'])}</h2>"]
        outcome = r["run"].get("outcome", "?")
        steal = r["run"].get("steal_ms")  # runs before 2026-12-20 did not record it
        steal_text = (" Host steal over the run (time the hypervisor ran something else on our CPUs): "
                      + ", ".join(f"{cpu} {ms / 1e3:.2f} s" for cpu, ms in steal.items()) + ".") if steal else ""
        parts.append(f"<p>Outcome: <b>{html.escape(outcome)}</b>. {html.escape(r['run'].get('detail', ''))}"
                     f"{html.escape(steal_text)}</p>")
        for crash in r["run"].get("crashes", []):
            parts.append(f"<p class='bad'>{html.escape(crash['name'])} exited with code {crash['returncode']}:</p>"
                         f"<pre>{html.escape(crash['log_tail'])}</pre>")
        log = r.get("_log")
        if log is not None and len(log):
            gif = animate_run(log, run_dir / "scenario.json.gz", run_dir / "run.gif") \
                if (run_dir / "scenario.json.gz").exists() else None
            if gif is not None:
                parts.append(f"<img alt='run animation' src='{rel}/run.gif'>")
            else:
                parts.append("<p>No animation: the world's renderer or the scenario file is not available.</p>")
            plot_motion(log, run_dir / "motion.png")
            parts.append(f"<h3>Vehicle motion and ECU state (from the bus)</h3><img alt='motion' src='{rel}/motion.png'>")
            parts.append("<h3>ECU state timeline</h3>" + _table(["t [s]", "state", "reason"],
                         [[c["t_s"], c["state"], c["reason"]] for c in timeline]))
            lim = bus.get("limiter", {})
            parts.append("<h3>ECU limiter and receive diagnostics (final, saturating)</h3>"
                         + _table(list(lim.get("clamps", {})) + list(lim.get("diag", {})),
                                  [list(lim.get("clamps", {}).values()) + list(lim.get("diag", {}).values())]))
            parts.append("<h3>Comfort from the bus (nuPlan bounds, 10 Hz, Savitzky–Golay)</h3>"
                         + _table(["signal", "worst", "bound", "ok"],
                                  [[k, comfort.get("worst", {}).get(k), COMFORT_BOUNDS[k],
                                    comfort.get("checks", {}).get(k.replace("_min", "").replace("_max", ""))]
                                   for k in COMFORT_BOUNDS]))
            dc = r.get("data_check", {})
            parts.append("<h3>No data lost</h3><p>" + html.escape(
                "candump vs senders: " + ("all frames accounted for" if dc.get("ok") else f"MISMATCH {dc}")
                + "; " + "; ".join(f"{k}: {v}" for k, v in dc.items() if k != "ok")) + "</p>")
            e2e = bus.get("e2e", {})
            statuses = sorted({s for row in e2e.values() for s in row})
            parts.append("<h3>Frames on the bus by E2E status</h3>"
                         + _table(["message", *statuses], [[m, *[row.get(s, 0) for s in statuses]] for m, row in e2e.items()]))
        else:
            parts.append("<p class='bad'>No bus log was recorded.</p>")
        if r["watchdog"]:
            plot_latency(r["watchdog"], run_dir / "latency.png")
            w = r["watchdog"]
            lockstep = ("Lock-step run: deadline misses are counted on the simulated clock (none can occur); "
                        f"the plot shows wall-clock inference and cycle times, {w.get('wall_over_budget')} cycles "
                        "over the budget in wall time. ") if w.get("mode") == "lock-step" else ""
            parts.append(f"<h3>Planner latency</h3><p>{lockstep}{w.get('cycles')} cycles, {w.get('deadline_misses')} deadline "
                         f"misses, {w.get('rejected_plans', 0)} rejected plans, longest streak {w.get('longest_miss_streak')}, budget {w.get('budget_ms')} ms. "
                         f"<a href='{rel}/watchdog/report.html'>Full watchdog report</a>.</p>"
                         f"<img alt='latency' src='{rel}/latency.png'>")
        else:
            parts.append("<p>No watchdog report (the planner did not run or wrote none).</p>")
        logs = sorted((run_dir / "logs").glob("*.log")) if (run_dir / "logs").exists() else []
        links = [f"<a href='{rel}/bus.log'>bus.log</a>"] + [f"<a href='{rel}/logs/{p.name}'>{p.name}</a>" for p in logs]
        parts.append("<p>Logs: " + " · ".join(links) + "</p>")
        sections.append("\n".join(parts))
    cls = 100.0 * float(np.mean(scores)) if scores else None
    aggregate = f"CLS {cls:.1f} over {len(scores)} scored scenario(s)" if cls is not None else "no scored scenarios"
    score_table = _table(["scenario", "outcome", *SCORE_TITLES, "comfort (bus)", "ECU final"], score_rows)
    meta = "".join(f"<li>{html.escape(k)}: {html.escape(str(v))}</li>" for k, v in header.items())
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>lap-rig report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:70em}}table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}.bad{{color:#b00}}pre{{background:#f4f4f4;padding:.5em}}</style>
</head><body><h1>lap-rig: hardware-in-the-loop run</h1><ul>{meta}</ul>
<h2>Scores</h2><p>{html.escape(aggregate)} (CLS-style: mean of the world's per-scenario scores × 100).</p>{score_table}
{''.join(sections)}</body></html>"""
    path = report_dir / "report.html"
    path.write_text(page)
    (report_dir / "rig.json").write_text(json.dumps(
        {"header": header, "cls": cls, "runs": [{k: v for k, v in r.items() if k != "_log"} for r in runs]},
        indent=2, default=float))
    return path
