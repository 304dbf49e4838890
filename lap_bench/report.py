"""`lap-bench report`: the README's performance section, rendered from `lap-bench` JSON files.

    lap-bench report reports/lap-bench/latency.json reports/lap-bench/loop.json \\
        reports/lap-bench/bus.json reports/lap-bench/train.json --readme README.md

Each file is one real run; its command, machine, date and load average go next to its table, and
a figure is written only if a run measured it. With --readme the text between the markers
`<!-- lap-bench report: begin -->` and `<!-- lap-bench report: end -->` is replaced (the markers
must be there); without it the section is printed.
"""
from __future__ import annotations

import json
from pathlib import Path

BEGIN, END = "<!-- lap-bench report: begin -->", "<!-- lap-bench report: end -->"


class ReportError(ValueError):
    pass


def _provenance(res: dict, path: Path, threads: bool = True) -> str:
    """threads: whether the benchmark process's own torch threads matter (latency, train); the
    loop's planner runs in lap-vehicle with its own setting, the hub has no torch at all."""
    m = res.get("machine", {})
    load = m.get("load_average_1_5_15") or [float("nan")]
    end = m.get("load_average_at_end") or [float("nan")]
    torch = f", torch {m.get('torch', '-')}, {m.get('torch_threads', '-')} torch thread(s)" if threads else ""
    return (f"`{m.get('command', '?')}` on {m.get('date_utc', '?')}, {m.get('cpu_model', '?')}, "
            f"{m.get('cores_usable', '?')} cores{torch}; load average {load[0]:.2f} at the start, {end[0]:.2f} at the "
            f"end (raw: `{path}`)")


def _targets(res: dict) -> list[str]:
    return [f"- {name}: **{'met' if ok else 'not met'}**" for name, ok in res.get("targets", {}).items()]


def _latency(res: dict, path: Path) -> list[str]:
    m = res["method"]
    L = [f"#### Plan latency, {m['threads']} torch thread(s) (`lap-bench latency`)", "", _provenance(res, path) + ".", "",
         f"{m['iterations']} interleaved iterations after {m['warmup_iterations']} warm-up, {m['scenes']} scenes "
         f"({m['scene_source']}); CPU fp32 matmul peak {res['cpu_peak_gflops']:.1f} GFLOP/s.", "",
         "| planner | solver | steps | K | GFLOP/plan | p50 ms | p90 ms | p99 ms | max ms | × FLOP floor |",
         "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, p in res["planners"].items():
        ms = p["ms"]
        L.append(f"| {name} | {p['solver']} | {p['steps']} | {p['K']} | {p['gflops_per_plan']:.3f} | {ms['p50']:.1f} | "
                 f"{ms['p90']:.1f} | {ms['p99']:.1f} | {ms['max']:.1f} | {p['p50_over_floor']:.1f} |")
    r = res["ratios"]
    L += ["", f"Speed-up LAP o1s1 vs the 10-step baseline {r['speedup_o1s1_vs_dp']['of_medians']:.2f}× "
              f"(paired {r['speedup_o1s1_vs_dp']['paired_median']:.2f}×), o1s2 "
              f"{r['speedup_o1s2_vs_dp']['of_medians']:.2f}×; K = 8 costs {r['cost_k8_vs_o1s1_k1']['of_medians']:.2f}× "
              f"one proposal and {r['cost_k8_vs_o1s1_k3']['of_medians']:.2f}× K = 3.", ""]
    return L + _targets(res) + [""]


def _placement(res: dict) -> str:
    cpus = res.get("cpus")
    if isinstance(cpus, dict):
        return (f"lap-vehicle's planning thread alone on CPU {','.join(map(str, cpus['planner']))} and everything "
                f"else on {','.join(map(str, cpus['bench']))} (`--planner-cpus {res.get('planner_cpus', 'auto')}`)")
    return "not pinned to CPUs" + (" (`--planner-cpus none`)" if cpus == "not pinned" else " (before `--planner-cpus`)")


def _refined(res: dict) -> str:
    """Cycles that refined: planning cycles less those that only picked (skipped or stopped)."""
    if not res.get("refine", True):
        return "off"
    if "refine_skipped_cycles" not in res:  # a file from before the figure existed
        return "not recorded"
    return str(res["planning_cycles"] - res["refine_skipped_cycles"] - res.get("refine_abandoned_cycles", 0))


def _configuration(res: dict) -> str:
    from .loop import toml_literal

    overrides = res.get("vehicle_config_overrides") or {}
    given = ", ".join(f"`[{section}] {key} = {toml_literal(value)}`" for section, values in overrides.items()
                      for key, value in values.items())
    return f"its default configuration{' but ' + given if given else ''}"


def _steal(res: dict) -> str:
    steal = res.get("steal_ms")
    if not steal:
        return "not recorded"
    wall_s = sum(r.get("wall_s") or 0.0 for r in res["per_run"])
    return ", ".join(f"{cpu} {ms / 1e3:.1f} s ({100 * ms / 1e3 / wall_s:.1f} %)" if wall_s else f"{cpu} {ms / 1e3:.1f} s"
                     for cpu, ms in steal.items())


def _loop_row(name: str, res: dict) -> str:
    c, j = res["cycle_ms"], res["setpoint_jitter_ms"]
    return (f"| {name} | {res['planning_cycles']} | {_refined(res)} | {res['deadline_misses']} | {c['p50']:.1f} | {c['p99']:.1f} | "
            f"{c['max']:.1f} | {j['p50']:.3f} | {j['p99']:.3f} | {j['max']:.3f} | {res['setpoint_late_ticks']} | {_steal(res)} |")


def _loop(res: dict, path: Path) -> list[str]:
    arms = [("A" if "compare" in res else "", res)] + ([("B", res["compare"])] if "compare" in res else [])
    compared = ""
    if "compare" in res:
        compared = (f" Two arms alternate run by run on the same scenarios: A, lap-vehicle with {_configuration(res)}; "
                    f"B, with {_configuration(res['compare'])}.")
    return [f"#### The runtime on the rig (`lap-bench loop`)", "", _provenance(res, path, threads=False) + ".", "",
            "| arm | planning cycles | refined | deadline misses | cycle p50 ms | p99 ms | max ms | setpoint jitter p50 ms | p99 ms | max ms | late ticks | host steal time |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"] + [_loop_row(n, a) for n, a in arms] + ["",
            f"{res['runs']} run(s) of `{res['scenario']}`{' per arm' if compared else ''}, budget {res['budget_ms']:.0f} ms."
            f"{compared or ' lap-vehicle with ' + _configuration(res) + '.'} lap-vehicle ran "
            f"{res.get('lap_vehicle_torch_threads', 1)} torch thread; the hub, the ECU and "
            f"the world simulator all on these cores, {_placement(res)}; "
            f"the hub {'under SCHED_FIFO ' + str(res['hub_rt_priority']) if res.get('hub_rt_priority') else 'at normal priority'}. "
            f"Rejected plans (on time, but not usable: {res.get('rejected_plans', 'not recorded')}) are not deadline misses."
            + _skipped(arms) + _attribution(arms) + _low_steal(arms), ""] + _targets(res) + [""]


def _skipped(arms: list) -> str:
    """Planning deadlines passed over without a cycle, per arm (runs before session 32 lack them)."""
    counts = [(name, a["skipped_deadlines"]) for name, a in arms if "skipped_deadlines" in a]
    if not counts:
        return ""
    return (" Planning deadlines passed over without a cycle (skipped, counted against the zero-miss target): "
            + ", ".join(f"{name} {n}" if name else str(n) for name, n in counts) + ".")


def _low_steal(arms: list) -> str:
    """The runs with little host steal, per arm (loop.low_steal_text; runs before 2026-12-20 lack it)."""
    from .loop import low_steal_text

    lines = [(f"{name}, " if name else "") + low_steal_text(a) for name, a in arms if low_steal_text(a)]
    return (" Judged on all runs; " + "; ".join(lines) + ".") if lines else ""


def _attribution(arms: list) -> str:
    """The watchdog's split of the misses by the planning thread's own CPU time, per arm (runs
    before 2026-12-19 did not record it)."""
    from .loop import attribution_text

    recorded = [(name, a["overrun_attribution"]) for name, a in arms if a.get("overrun_attribution")]
    if not recorded:
        return ""
    return " Deadline misses by the planning thread's own CPU time: " + "; ".join(
        (f"{name}, " if name else "") + attribution_text(split) for name, split in recorded) + "."


def _bus(res: dict, path: Path) -> list[str]:
    L = [f"#### Loopback hub (`lap-bench bus`)", "", _provenance(res, path, threads=False) + ".", "",
         "| clients (1 sender) | frames/s per receiver | frames/s delivered | all delivered |", "|---:|---:|---:|---|"]
    for row in res["throughput"]:
        L.append(f"| {row['clients']} | {row['frames_per_s_per_receiver']:,.0f} | {row['frames_per_s_delivered_total']:,.0f} | "
                 f"{'yes' if row['all_delivered'] else '**no**'} |")
    L += ["", "| one-way latency | clients | p50 ms | p90 ms | p99 ms | max ms |", "|---|---:|---:|---:|---:|---:|"]
    for key, label in (("latency_raw_client", "raw sockets (the hub's own cost)"), ("latency_python_can_client", "python-can")):
        for lat in res.get(key, []):
            L.append(f"| {label} | {lat['clients']} | {lat['p50_ms']:.3f} | {lat['p90_ms']:.3f} | {lat['p99_ms']:.3f} | {lat['max_ms']:.3f} |")
    return L + [""]


def _train(res: dict, path: Path) -> list[str]:
    L = [f"#### Training throughput (`lap-bench train`)", "", _provenance(res, path) + ".", "",
         f"Config `{res['config']}`, batch {res['batch_size']}, {res['steps']} timed steps after {res['warmup_steps']} "
         f"warm-up, data: {res['data']}.", "",
         "| stage | amp | samples/s | step p50 ms | p90 ms |", "|---|---|---:|---:|---:|"]
    for key, s in res["stages"].items():
        stage = key.removesuffix("_bf16")
        L.append(f"| {stage} | {s.get('amp', 'fp32')} | {s['samples_per_s']:.1f} | {s['step_ms']['p50']:.0f} | {s['step_ms']['p90']:.0f} |")
    return L + [""]


def _features(res: dict, path: Path) -> list[str]:
    L = [f"#### Feature builder (`lap-bench features`)", "", _provenance(res, path, threads=False) + ".", "",
         f"`{res['set']}`: {res['snapshots']} expert-driven snapshots of {res['scenarios']} scenarios, "
         f"{res['repeats']} interleaved passes; {res['lanes_per_snapshot']['mean']:.1f} lanes per snapshot "
         f"(max {res['lanes_per_snapshot']['max']}), {res['agents_per_snapshot']['mean']:.1f} agents.", "",
         "| build_features | p50 ms | p90 ms | p99 ms | max ms |", "|---|---:|---:|---:|---:|"]
    for key, label in (("uncached_ms", "every lane cut on every call"), ("cached_ms", "with the LaneCache (runtime)")):
        r = res[key]
        L.append(f"| {label} | {r['p50']:.2f} | {r['p90']:.2f} | {r['p99']:.2f} | {r['max']:.2f} |")
    return L + ["", f"Speed-up at p50: {res['speedup_p50']:.2f}×.", ""]


RENDER = {"latency": _latency, "loop": _loop, "bus": _bus, "train": _train, "features": _features}


def render(paths: list[Path]) -> str:
    L = [BEGIN, "<!-- generated by `lap-bench report`; edit the runs, not this text -->", ""]
    for path in paths:
        try:
            res = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ReportError(f"{path}: not a readable lap-bench JSON file ({exc})") from exc
        kind = res.get("benchmark")
        if kind not in RENDER:
            raise ReportError(f"{path}: field 'benchmark' is {kind!r}; expected one of {sorted(RENDER)} "
                              f"(write it with `lap-bench <benchmark> --json FILE`)")
        try:
            L += RENDER[kind](res, Path(path))
        except KeyError as exc:
            raise ReportError(f"{path}: a {kind} result without the field {exc}; rerun `lap-bench {kind} --json`") from exc
    return "\n".join(L + [END])


def replace_section(text: str, section: str, where: str = "README") -> str:
    a, b = text.find(BEGIN), text.find(END)
    if a < 0 or b < a:
        raise ReportError(f"{where}: no '{BEGIN}' ... '{END}' block to replace; add the two markers where the "
                          f"section belongs")
    return text[:a] + section + text[b + len(END):]


def add_args(p) -> None:
    p.add_argument("files", nargs="+", type=Path, metavar="JSON", help="lap-bench result files, in section order")
    p.add_argument("--readme", type=Path, default=None, metavar="FILE",
                   help="replace the marked block in this file (default: print the section)")


def main(args) -> int:
    section = render(args.files)
    if args.readme is None:
        print(section)
        return 0
    args.readme.write_text(replace_section(args.readme.read_text(), section, str(args.readme)))
    print(f"lap-bench report: wrote the performance section of {args.readme} from {len(args.files)} run(s)")
    return 0
