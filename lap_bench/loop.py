"""`lap-bench loop`: the runtime on the HIL rig, cycle times, deadline misses, setpoint jitter.

Each scenario runs on a fresh bench exactly as `lap-rig` runs it (firmware_sim.rig: the hub,
`lap-vehicle`, `lap-ecu` and `lap-sim run` as separate processes on one bus, the whole bus
recorded to bus.log), with the planning budget set by a runtime config file (`--budget-ms`).
Scenarios are run in turn, the list repeated, until at least `--cycles` planning cycles (cycles
that had valid inputs, i.e. not idle before engagement) are on record. A TYPE-SEED scenario
without a duration is generated long enough for all cycles in one run.

Figures:
- planning cycles, deadline misses and the longest miss streak: the runtime's latency watchdog
  (watchdog/report.json of each run, summed);
- planning-cycle time p50 / p99 / max: from the bus, PLANNER_STATUS.LAST_CYCLE_TIME of every
  status frame with INPUTS_VALID = 1 (10 Hz, so about one sample per cycle; resolution 0.01 ms);
  the watchdog's own per-run maxima are listed too;
- setpoint jitter: the period error |dt - 20 ms| between consecutive PLANNER_COMMAND frames in
  bus.log (log timestamps: the hub's relay time, or the kernel's on SocketCAN), p50 / p99 / max,
  gaps included, the frame that withdraws the engage request at the stream's stop left out;
  beside it the same period error and the lateness after each deadline at the sender, read just
  before each write by the setpoint thread, or by the timed transmit's C thread (the watchdog
  report's `setpoints.send_*`, with `setpoints.transmit`), so a late frame can be told apart: left
  us late, or delayed between our send and the log's stamp.
"""
from __future__ import annotations

import json
import math
import os
import re
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from firmware_sim.rig.bench import HUB_RT_PRIORITY
from firmware_sim.rig.host import HOST_STEAL_VOIDS_TIMING_S
from lap_vehicle.runtime.timing import DelayHistogram
from lap_vehicle.runtime.watchdog import SLOWED_FACTOR, waited_split_text

from . import percentiles_ms, scenario_for_spec

REPO = Path(__file__).resolve().parent.parent


def scenarios(name: str, cycles: int) -> list:
    """Scenarios for a file, a directory, a named set or TYPE-SEED[-DURATION]."""
    from firmware_sim.world.cli import resolve_scenario
    from firmware_sim.world.scenario import load_scenario
    from firmware_sim.world.sets import list_set, set_specs

    path = Path(name)
    if path.is_file():
        return [load_scenario(path)]
    if path.is_dir():
        return [load_scenario(f) for f in list_set(str(path))]
    try:
        specs = set_specs(name)
    except (KeyError, ValueError):
        specs = None
    if specs is not None:
        return [scenario_for_spec(s) for s in specs]
    return [resolve_scenario(name, duration=max(15.0, cycles / 10.0 + 2.0))]


def parse_overrides(items: list[str]) -> dict[str, dict]:
    """['loop.refine_stage_guard=false', ...] → {'loop': {'refine_stage_guard': False}}; values are
    TOML literals. ValueError names the bad item."""
    import tomllib

    out: dict[str, dict] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not (sep and dot and section and name):
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. loop.refine_stage_guard=false")
        try:
            out.setdefault(section, {})[name] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            raise ValueError(f"--set {item!r}: {value!r} is not a TOML value (true, 1.5, \"text\")") from None
    return out


def _config_file(run_dir: Path, budget_ms: float, refine: bool = True, torch_threads: int | None = None,
                 overrides: dict[str, dict] | None = None) -> Path:
    """The lap-vehicle config of a run: the budget, refinement on or off, torch threads, and any
    `overrides` ({section: {key: value}}, `--set`), checked by the runtime's own loader."""
    from lap_vehicle.config import load_config

    sections: dict[str, dict] = {"loop": {"budget_ms": float(budget_ms), "refine": bool(refine)}}
    if torch_threads is not None:  # otherwise the runtime's default (default_config.toml)
        sections["runtime"] = {"torch_threads": int(torch_threads)}
    sections = _merge(sections, overrides or {})
    text = "# written by lap-bench loop\n" + "".join(
        f"[{section}]\n" + "".join(f"{key} = {toml_literal(v)}\n" for key, v in values.items())
        for section, values in sections.items())
    path = run_dir / "lap-vehicle.toml"
    path.write_text(text)
    load_config(path)  # an unknown key or a wrong type fails here, naming the field
    return path


def toml_literal(value) -> str:
    """A config value as TOML writes it (true, 0.25, "text")."""
    return "true" if value is True else "false" if value is False else json.dumps(value)


def _merge(base: dict, more: dict) -> dict:
    """{section: {key: value}} of `base` with `more`'s values over it (neither is changed)."""
    out = {section: dict(values) for section, values in base.items()}
    for section, values in more.items():
        out.setdefault(section, {}).update(values)
    return out


def run_scenario(scn, run_dir: Path, model: Path, budget_ms: float, timeout_factor: float,
                 hub_rt_priority: int = 0, refine: bool = True, torch_threads: int | None = None,
                 planner_cpus: str = "auto", overrides: dict[str, dict] | None = None) -> dict:
    """One scenario on a fresh bench, exactly as lap-rig runs it, with the given planning budget."""
    from argparse import Namespace

    from firmware_sim.rig.cli import Rig

    run_dir.mkdir(parents=True, exist_ok=True)
    rig = Rig(Namespace(can=None, model=model, timeout_factor=timeout_factor, hub_rt_priority=hub_rt_priority,
                        planner_cpus=planner_cpus))
    record = rig.run_scenario(scn, run_dir, vehicle_args=("--config", str(_config_file(run_dir, budget_ms, refine, torch_threads, overrides))))
    report = run_dir / "watchdog" / "report.json"
    record["watchdog"] = json.loads(report.read_text()) if report.is_file() else None
    record["bus"] = bus_figures(run_dir / "bus.log")
    world = run_dir / "world.json"  # the world's score of the run (lap-sim run --json), when it wrote one
    record["world_score"] = json.loads(world.read_text()).get("score") if world.is_file() else None
    return record


def bus_figures(log_path: Path) -> dict:
    """PLANNER_COMMAND periods and PLANNER_STATUS cycle times from a candump log."""
    import can

    from lap_vehicle.bus import Decoder, message_specs

    specs = message_specs()
    cmd_id, status_id = specs["PLANNER_COMMAND"].frame_id, specs["PLANNER_STATUS"].frame_id
    period = specs["PLANNER_COMMAND"].cycle_time_s
    decoder = Decoder()
    t_cmd, engaged, cycle_s = [], [], []
    if log_path.is_file():
        for msg in can.LogReader(str(log_path)):
            if msg.arbitration_id == cmd_id:
                t_cmd.append(msg.timestamp)
                d = decoder.decode(msg.arbitration_id, msg.data)
                engaged.append(d.values is not None and int(d.values["ENGAGE_REQUEST"]) == 1)
            elif msg.arbitration_id == status_id:
                d = decoder.decode(msg.arbitration_id, msg.data)
                if d.values is not None and d.usable and int(d.values["INPUTS_VALID"]) == 1:
                    cycle_s.append(float(d.values["LAST_CYCLE_TIME"]) / 1e3)
    # The stream's last frame withdraws the engage request as it stops, at once and off its
    # 20 ms grid (SetpointStream.stop): not a period error of the stream, so it is left out.
    stop_frame = len(t_cmd) >= 2 and not engaged[-1] and t_cmd[-1] - t_cmd[-2] < 0.5 * period
    if stop_frame:
        t_cmd = t_cmd[:-1]
    dt = np.diff(np.asarray(t_cmd, dtype=float))
    return {"setpoint_frames": len(t_cmd), "period_s": period, "period_errors_s": np.abs(dt - period).tolist(),
            "late_ticks": int(np.sum(dt > 1.5 * period)), "status_cycle_times_s": cycle_s,
            "stop_frame_left_out": bool(stop_frame)}


def _sum_causes(watchdogs: list[dict]) -> dict[str, int]:
    total: dict[str, int] = {}
    for w in watchdogs:
        for cause, n in w.get("miss_causes", {}).items():
            total[cause] = total.get(cause, 0) + n
    return total


def _sum_attribution(watchdogs: list[dict]) -> dict[str, int]:
    """The watchdogs' overrun attribution summed: waited for a core / computed too long / unknown."""
    total = {"waited": 0, "work": 0, "unknown": 0}
    for w in watchdogs:
        for kind, n in (w.get("overrun_attribution") or {}).items():
            total[kind] = total.get(kind, 0) + n
    return total


def _sum_threads(watchdogs: list[dict]) -> dict[str, dict]:
    """Each thread's CPU and run-queue seconds summed over the runs, by name; a thread without a
    Python name (torch's, the C transmit thread) is reported as kernel-name:tid, summed by its
    kernel name, and python-can's 'Notifier for bus "<the run's bus>"' as one Notifier."""
    total: dict[str, dict] = {}
    for w in watchdogs:
        for name, t in (w.get("threads") or {}).items():
            kernel, _, tid = name.rpartition(":")
            key = kernel if kernel and tid.isdigit() else re.sub(r'"[^"]*"', '"…"', name)
            into = total.setdefault(key, {"cpu_s": 0.0, "queued_s": 0.0, "runs": 0})
            into["cpu_s"] = round(into["cpu_s"] + t.get("cpu_s", 0.0), 3)
            into["queued_s"] = round(into["queued_s"] + t.get("queued_s", 0.0), 3)
            into["runs"] += 1
    return total


def _wait_spread(watchdogs: list[dict]) -> dict[str, dict]:
    """The planning thread's waits (the watchdog's `waits`) over the runs: for the cycle's wait
    and each part and stage, the median over the runs of each run's p99, and the longest."""
    parts: dict[str, list[dict]] = {}
    for w in watchdogs:
        waits = w.get("waits") or {}
        for name in ("cycle", "queued", "steal", "blocked"):
            if waits.get(name):
                parts.setdefault(name, []).append(waits[name])
        for name, stats in (waits.get("stages") or {}).items():
            parts.setdefault(f"stage:{name}", []).append(stats)
    spread = {}
    for name, stats in parts.items():
        p99 = [s["p99_ms"] for s in stats if math.isfinite(s.get("p99_ms", math.nan))]
        top = [s["max_ms"] for s in stats if math.isfinite(s.get("max_ms", math.nan))]
        if p99:
            spread[name] = {"p99_median_ms": round(float(np.median(p99)), 3), "max_ms": round(max(top), 3)}
    return spread


def _run_row(r: dict) -> dict:
    wd = r["watchdog"] or {}
    stages = wd.get("stages", {})
    return {"scenario": r["scenario"], "outcome": r["outcome"], "detail": r["detail"], "wall_s": r["wall_s"],
            "planning_cycles": r["planning_cycles"], "cycles": wd.get("cycles"),
            "deadline_misses": wd.get("deadline_misses"), "skipped_deadlines": wd.get("skipped_deadlines", 0),
            "rejected_plans": wd.get("rejected_plans", 0),
            "miss_causes": wd.get("miss_causes", {}), "outcomes": wd.get("outcomes"),
            "watchdog_cycle_ms": stages.get("cycle"), "watchdog_inference_ms": stages.get("inference"),
            "watchdog_inference_cpu_ms": stages.get("inference_cpu"), "steal_ms": r.get("steal_ms"),
            "overrun_attribution": wd.get("overrun_attribution"), "overruns": wd.get("overruns", []),
            "waits": wd.get("waits"), "threads": wd.get("threads"),
            "world_score": r.get("world_score"), "bus": r["bus"]}


def run(args) -> dict:
    from firmware_sim.rig.cli import RigError, bench_cpus, prerequisites

    model = Path(args.model)
    missing = prerequisites(model)
    if missing:
        raise SystemExit("lap-bench loop: cannot start the rig:\n" + "\n".join(f"  - {m}" for m in missing))
    try:
        bench_cpus(args.planner_cpus, os.sched_getaffinity(0))
    except RigError as exc:
        raise SystemExit(f"lap-bench loop: {exc}") from None
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.report_dir) if args.report_dir else REPO / "reports" / "lap-bench" / f"loop-{stamp}"
    try:
        overrides = parse_overrides(args.set or [])
        arms = [overrides]
        if args.compare:  # the second arm: --set and then --compare
            arms.append(_merge(overrides, parse_overrides(args.compare)))
        import tempfile

        with tempfile.TemporaryDirectory() as check_dir:  # a bad --set or --compare fails before any run
            for arm in arms:
                _config_file(Path(check_dir), args.budget_ms, not args.no_refine, args.torch_threads, arm)
    except ValueError as exc:  # ConfigError is one
        raise SystemExit(f"lap-bench loop: {exc}") from None
    scns = scenarios(args.scenario, args.cycles)
    # With --compare the two arms alternate run by run on the same scenario, so a host that slows
    # down for a while (steal time on a shared machine) costs both alike.
    runs: list[list[dict]] = [[] for _ in arms]
    planning = [0 for _ in arms]
    stop = False
    while min(planning) < args.cycles and sum(map(len, runs)) < args.max_runs and not stop:
        scn = scns[len(runs[0]) % len(scns)]
        for arm, arm_overrides in enumerate(arms):
            n = sum(map(len, runs))
            arm_name = "AB"[arm] if len(arms) > 1 else ""
            print(f"lap-bench loop: run {n + 1}{' ' + arm_name if arm_name else ''}: {scn.id} "
                  f"({planning[arm]}/{args.cycles} planning cycles so far)", flush=True)
            rec = run_scenario(scn, out / f"{n:03d}-{scn.id}{'-' + arm_name if arm_name else ''}", model, args.budget_ms, args.timeout_factor,
                               args.hub_rt_priority, refine=not args.no_refine, torch_threads=args.torch_threads,
                               planner_cpus=args.planner_cpus, overrides=arm_overrides)
            wd = rec["watchdog"] or {}
            rec["planning_cycles"] = sum(n for k, n in wd.get("outcomes", {}).items() if k != "idle")
            planning[arm] += rec["planning_cycles"]
            runs[arm].append(rec)
            if rec["outcome"] != "completed" and rec["planning_cycles"] == 0:
                print(f"lap-bench loop: {scn.id}: {rec['outcome']} ({rec['detail']}) without a planning cycle; stopping",
                      flush=True)
                stop = True
                break
    res = {"report_dir": str(out), "model": str(model), "budget_ms": args.budget_ms, "scenario": args.scenario,
           "refine": not args.no_refine,
           "lap_vehicle_torch_threads": args.torch_threads or 1,  # 1: the runtime's default
           "planner_cpus": args.planner_cpus, "cpus": runs[0][0].get("cpus") if runs[0] else None,
           "cycles_requested": args.cycles, "hub_rt_priority": args.hub_rt_priority,
           **_figures(runs[0], args.budget_ms), "vehicle_config_overrides": overrides}
    if len(arms) > 1:
        res["compare"] = {"vehicle_config_overrides": arms[1], **_figures(runs[1], args.budget_ms)}
    return res


# At 0.3 s in a run of about 17 s (2 %) the misses of session 18 had begun (every run with 4 or
# more misses had at least 0.9 s). Under it the host can still slow a run down (the watchdog's
# work_slowed): little steal is not a quiet host.
LOW_STEAL_S = HOST_STEAL_VOIDS_TIMING_S


def _low_steal_run(run: dict) -> bool:
    steal = run.get("steal_ms")
    return bool(steal) and max(steal.values()) < LOW_STEAL_S * 1e3


def _mean(values: list) -> float | None:
    scored = [float(v) for v in values if v is not None]
    return sum(scored) / len(scored) if scored else None


def _sender_histogram(wds: list[dict], name: str) -> dict | None:
    """The setpoint thread's `name` histograms of all runs, merged: n, p50 / p99 / max [ms]."""
    parts = [(w.get("setpoints") or {}).get(name) for w in wds]
    if not parts or any(p is None for p in parts):
        return None
    merged = DelayHistogram.from_dict(parts[0])
    for part in parts[1:]:
        merged.merge(DelayHistogram.from_dict(part))
    summary = merged.to_dict()
    return {"n": summary["n"], "p50": summary["p50_ms"], "p99": summary["p99_ms"], "max": summary["max_ms"],
            "bin_ms": summary["bin_ms"]}


def _count_by(values) -> dict[str, int]:
    return dict(Counter(values))


def _figures(runs: list[dict], budget_ms: float) -> dict:
    """The summed figures of one arm's runs, its targets, and the same figures over the runs with
    little host steal (`low_steal`: under LOW_STEAL_S on every CPU). The targets are judged on
    all runs."""
    errors_by_run = [r["bus"].pop("period_errors_s") for r in runs]
    status_by_run = [r["bus"].pop("status_cycle_times_s") for r in runs]
    errors = [e for run_errors in errors_by_run for e in run_errors]
    status = [c for run_status in status_by_run for c in run_status]
    wds = [r["watchdog"] for r in runs if r["watchdog"]]
    planning = sum(r["planning_cycles"] for r in runs)
    res = {
        "refine_skipped_cycles": sum((w.get("refine") or {}).get("skipped_late_cycles", 0) for w in wds),
        "refine_cost_probes": sum((w.get("refine") or {}).get("cost_probes", 0) for w in wds),
        "refine_abandoned_cycles": sum((w.get("refine") or {}).get("abandoned", 0) for w in wds),
        # of the cycles that skipped or stopped it, those whose picked proposal was refined alone
        "refine_lite_cycles": sum(((w.get("refine") or {}).get("lite") or {}).get("refined_cycles", 0) for w in wds),
        # how the runs drove: the world's mean score over the runs that have one (mean world score)
        "world_score_mean": _mean([r.get("world_score") for r in runs]),
        "runs": len(runs),
        "cycles": sum(w["cycles"] for w in wds), "planning_cycles": planning,
        "deadline_misses": sum(w["deadline_misses"] for w in wds),
        # planning deadlines the loop passed over without a cycle (the one before ran past the next
        # deadline): no cycle, so no watchdog record, and a missed deadline all the same
        "skipped_deadlines": sum(w.get("skipped_deadlines", 0) for w in wds),
        # On time, but the plan was unusable (model error, or the smoother found no trajectory
        # within the limits): not a timing figure, but a cycle without a fresh plan all the same.
        "rejected_plans": sum(w.get("rejected_plans", 0) for w in wds),
        "miss_causes": _sum_causes(wds),
        "overrun_attribution": _sum_attribution(wds),
        # where the planning thread did not compute (the watchdog's waits), and who else ran
        "planning_thread_waits_ms": _wait_spread(wds),
        "threads": _sum_threads(wds),
        "longest_miss_streak": max((w["longest_miss_streak"] for w in wds), default=0),
        "cycle_ms": percentiles_ms(status),
        "cycle_max_ms_watchdog": max((w["stages"]["cycle"]["max_ms"] for w in wds), default=float("nan")),
        "setpoint_jitter_ms": percentiles_ms(errors),
        "setpoint_frames": sum(r["bus"]["setpoint_frames"] for r in runs),
        "setpoint_late_ticks": sum(r["bus"]["late_ticks"] for r in runs),
        # the sender's own clock, before each send (None where a run's report has no such field)
        "setpoint_send_period_error_ms": _sender_histogram(wds, "send_period_error"),
        "setpoint_send_late_ms": _sender_histogram(wds, "send_late"),
        # how the stream sent, run by run: "timer" (the C thread), "python", or "python (why)"
        "setpoint_transmit": _count_by(((w.get("setpoints") or {}).get("transmit", "python") for w in wds)),
        "steal_ms": {cpu: round(sum((r.get("steal_ms") or {}).get(cpu, 0.0) for r in runs), 1)
                     for cpu in sorted({c for r in runs for c in (r.get("steal_ms") or {})})},
        "per_run": [_run_row(r) for r in runs],
    }
    res["targets"] = {f"0 deadline misses over >= 3000 planning cycles, budget {budget_ms:.0f} ms":
                      res["deadline_misses"] == 0 and res["skipped_deadlines"] == 0 and planning >= 3000
                      and budget_ms <= 60.0,
                      "setpoint jitter p99 <= 2 ms": res["setpoint_jitter_ms"]["p99"] <= 2.0}
    low = [i for i, r in enumerate(runs) if _low_steal_run(r)]
    res["low_steal"] = {
        "steal_below_s": LOW_STEAL_S, "runs": len(low),
        "planning_cycles": sum(runs[i]["planning_cycles"] for i in low),
        "deadline_misses": sum((runs[i]["watchdog"] or {}).get("deadline_misses", 0) for i in low),
        "cycle_ms": percentiles_ms([c for i in low for c in status_by_run[i]]),
        "setpoint_jitter_ms": percentiles_ms([e for i in low for e in errors_by_run[i]]),
        "world_score_mean": _mean([runs[i].get("world_score") for i in low]),
    }
    return res


def low_steal_text(res: dict) -> str:
    """One line on the runs with little host steal (`_figures`' low_steal), or '' if not recorded."""
    q = res.get("low_steal")
    if not q:
        return ""
    if not q["runs"]:
        return f"no run had under {q['steal_below_s']:g} s of host steal on every CPU"
    c, j = q["cycle_ms"], q["setpoint_jitter_ms"]
    return (f"the {q['runs']} of {res['runs']} runs with under {q['steal_below_s']:g} s of host steal on every CPU: "
            f"{q['planning_cycles']} planning cycles, {q['deadline_misses']} deadline miss{'' if q['deadline_misses'] == 1 else 'es'}, planning-cycle time "
            f"p99 {c['p99']:.1f} ms and max {c['max']:.1f} ms, setpoint jitter p99 {j['p99']:.3f} ms")


def table(res: dict) -> str:
    lines = [f"lap-bench loop: {res['runs']} run(s) of {res['scenario']}, budget {res['budget_ms']:.0f} ms, "
             f"report in {res['report_dir']}"]
    arms = [("", res)] + ([("B", res["compare"])] if "compare" in res else [])
    for name, arm in arms:
        if "compare" in res:
            lines.append(f"arm {name or 'A'}: config overrides {arm.get('vehicle_config_overrides') or 'none'}")
        lines += _arm_lines(arm)
    return "\n".join(lines)


def sender_timing_text(res: dict) -> str:
    """The setpoint thread's own send timing (`_sender_histogram`), one line."""
    period, late = res.get("setpoint_send_period_error_ms"), res.get("setpoint_send_late_ms")
    if not period or not late or not period["n"]:
        return "setpoint timing at the sender: not recorded"
    transmit = ", ".join(f"{mode}: {n} run(s)" for mode, n in (res.get("setpoint_transmit") or {}).items())
    return (f"at the sender, each send's own time ({transmit or 'transmit not recorded'}; "
            f"{period['bin_ms']:.2f} ms bins, upper edges): period error p50 "
            f"{period['p50']:.2f} ms, p99 {period['p99']:.2f} ms, max {period['max']:.2f} ms; lateness after "
            f"the deadline p50 {late['p50']:.2f} ms, p99 {late['p99']:.2f} ms, max {late['max']:.2f} ms")


def _arm_lines(res: dict) -> list[str]:
    c, j = res["cycle_ms"], res["setpoint_jitter_ms"]
    lines = [f"{'scenario':34s} {'outcome':10s} {'planning':>8s} {'misses':>6s} {'reject':>6s} {'wd p50':>7s} "
             f"{'wd p99':>7s} {'wd max':>7s} {'steal ms':>9s}"]
    for r in res["per_run"]:
        w = {k: (r["watchdog_cycle_ms"] or {}).get(k, float("nan")) for k in ("p50_ms", "p99_ms", "max_ms")}
        steal = max((r.get("steal_ms") or {}).values(), default=float("nan"))
        lines.append(f"{r['scenario']:34.34s} {r['outcome']:10s} {r['planning_cycles']:8d} {r['deadline_misses'] or 0:6d} "
                     f"{r.get('rejected_plans') or 0:6d} "
                     f"{w['p50_ms']:7.2f} {w['p99_ms']:7.2f} {w['max_ms']:7.2f} {steal:9.0f}")
    lines += [f"planning cycles {res['planning_cycles']} (of {res['cycles']} watchdog cycles), deadline misses "
              f"{res['deadline_misses']}, skipped deadlines {res.get('skipped_deadlines', 0)}, rejected plans {res.get('rejected_plans', 0)}, longest streak without a "
              f"fresh plan {res['longest_miss_streak']}"
              + (f"; causes: {'; '.join(f'{k}: {v}' for k, v in res['miss_causes'].items())}" if res.get('miss_causes') else ""),
              "deadline misses by the planning thread's CPU time: "
              + attribution_text(res.get("overrun_attribution")),
              waits_text(res),
              f"planning-cycle time (PLANNER_STATUS, inputs valid, n={c['n']}): p50 {c['p50']:.2f} ms, p99 {c['p99']:.2f} ms, "
              f"max {c['max']:.2f} ms; watchdog max {res['cycle_max_ms_watchdog']:.2f} ms",
              f"setpoint jitter |dt - 20 ms| over {res['setpoint_frames']} PLANNER_COMMAND frames: p50 {j['p50']:.3f} ms, "
              f"p99 {j['p99']:.3f} ms, max {j['max']:.3f} ms; {res['setpoint_late_ticks']} gaps > 30 ms",
              sender_timing_text(res),
              f"refinement: {res['refine_skipped_cycles']} cycles skipped it, {res.get('refine_abandoned_cycles', 0)} "
              f"stopped it (stage guard), {res.get('refine_lite_cycles', 0)} of those refined their pick alone, "
              f"{res['refine_cost_probes']} probes; mean world score "
              + (f"{res['world_score_mean']:.3f}" if res.get("world_score_mean") is not None else "not recorded")
              + "; host steal time "
              f"{res.get('steal_ms') or 'not recorded'} ms",
              "targets (issue 8): " + "; ".join(f"{k}: {'met' if v else 'not met'}" for k, v in res["targets"].items())]
    if low_steal_text(res):
        lines.append(low_steal_text(res))
    return lines


def waits_text(res: dict) -> str:
    """One line: where the planning thread did not compute, and the threads' CPU time."""
    spread = res.get("planning_thread_waits_ms") or {}
    if not spread:
        return "planning thread's waits: not recorded"
    parts = ", ".join(f"{name.removeprefix('stage:')} {s['p99_median_ms']:.2f}/{s['max_ms']:.2f}"
                      for name, s in spread.items())
    threads = ", ".join(f"{name} {t['cpu_s']:.1f} s" for name, t in
                        sorted((res.get("threads") or {}).items(), key=lambda item: -item[1]["cpu_s"]))
    return (f"planning thread's wall - CPU time per cycle, p99 (median over runs) / max ms: {parts}; "
            f"threads' CPU time: {threads or 'not recorded'}")


def attribution_text(attribution: dict | None) -> str:
    if not attribution:
        return "not recorded"
    slowed = attribution.get("work_slowed")
    slowed_text = ""
    if slowed:
        slowed_text = (f" ({slowed} of them with inference, the same arithmetic every cycle, at more than "
                       f"{SLOWED_FACTOR:g}x the run's median CPU time: the machine ran slower)")
    split = ""
    if any(attribution.get(f"waited_{part}") for part in ("queued", "steal", "blocked")):
        split = f" ({waited_split_text(attribution)})"
    return (f"{attribution.get('waited', 0)} waited for a core (its work fit the budget){split}, "
            f"{attribution.get('work', 0)} computed for longer than the budget" + slowed_text
            + (f", {attribution['unknown']} unknown" if attribution.get("unknown") else ""))


def add_args(p) -> None:
    p.add_argument("--scenario", default="smoke", metavar="NAME|FILE|DIR|SET",
                   help="as lap-rig: a scenario file, a directory, a named set, or TYPE-SEED[-DURATION] (default smoke)")
    p.add_argument("--cycles", type=int, default=3000, help="planning cycles to collect (default 3000, issue 8's target)")
    p.add_argument("--budget-ms", type=float, default=60.0, help="planning budget per cycle (default 60, issue 8's target)")
    p.add_argument("--model", default=str(REPO / "model" / "artifacts" / "lap.pt"), metavar="FILE")
    p.add_argument("--no-refine", action="store_true",
                   help="run lap-vehicle with [loop] refine = false (pick the best proposal only)")
    p.add_argument("--planner-cpus", default="auto", metavar="auto|none|LIST",
                   help="as lap-rig --planner-cpus (default auto: the planning thread on a CPU of its own)")
    p.add_argument("--torch-threads", type=int, default=None, metavar="N",
                   help="run lap-vehicle with [runtime] torch_threads = N (default: the runtime's default, 1)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="one more lap-vehicle config value for every run (repeatable; TOML value), e.g. "
                        "--set loop.refine_stage_guard=false --set runtime.gil_switch_interval_ms=0.25")
    p.add_argument("--compare", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a second arm with these config values on top of --set (repeatable): the two arms "
                        "alternate run by run until each has --cycles planning cycles; JSON 'compare' holds B")
    p.add_argument("--report-dir", default=None, metavar="DIR", help="default reports/lap-bench/loop-<UTC time>")
    p.add_argument("--max-runs", type=int, default=200, help="stop after this many scenario runs in any case")
    p.add_argument("--timeout-factor", type=float, default=3.0, help="as lap-rig --timeout-factor")
    p.add_argument("--hub-rt-priority", type=int, default=HUB_RT_PRIORITY, metavar="N",
                   help=f"as lap-rig --hub-rt-priority (default {HUB_RT_PRIORITY})")
