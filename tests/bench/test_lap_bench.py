"""lap-bench (issue 8's harness): JSON schema, derived artifacts, peak measurement, hub delivery.

No timing is asserted: these check that the harness measures the right things, not how fast.
"""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lap_vehicle.features import FEATURE_SHAPES
from lap_vehicle.planner_artifact import load_planner, read_metadata

REPO = Path(__file__).resolve().parents[2]
LAP = REPO / "model" / "artifacts" / "lap.pt"
DP = REPO / "model" / "artifacts" / "dp.pt"
needs_artifacts = pytest.mark.skipif(not (LAP.is_file() and DP.is_file()),
                                     reason="the shipped artifacts model/artifacts/lap.pt and dp.pt are not in this checkout")


@pytest.fixture(scope="module")
def scene():
    from model.synthetic import random_sample

    s = random_sample(np.random.default_rng(3), n_agents=12, n_static=2)
    return {k: s[k] for k in FEATURE_SHAPES}


@pytest.fixture(scope="module")
def derived(tmp_path_factory):
    from lap_bench.latency import derive_artifact

    torch.set_num_threads(1)
    shipped = load_planner(LAP)
    d = tmp_path_factory.mktemp("variants")
    return shipped, {"o1s1": derive_artifact(shipped, d / "o1s1.pt", 1, 1, 3),
                     "k8": derive_artifact(shipped, d / "k8.pt", 1, 1, 8)}


@needs_artifacts
def test_latency_json_schema(tmp_path):
    from lap_bench.cli import main

    out = tmp_path / "latency.json"
    assert main(["latency", "--iters", "2", "--warmup", "1", "--scenes", "1", "--peak-size", "256",
                 "--peak-repeats", "1", "--compare-padding", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for key in ("lap_o1s1_ms", "lap_o1s2_ms", "lap_k8_ms", "dp_10step_ms"):
        assert set(res[key]) >= {"p50", "p90", "p99"}, key
        assert all(np.isfinite(v) and v > 0 for v in res[key].values()), key
    for key in ("speedup_o1s1_vs_dp", "speedup_o1s2_vs_dp", "cost_k8_vs_o1s1_k3", "gflops_lap", "cpu_peak_gflops"):
        assert isinstance(res[key], float) and res[key] > 0, key
    assert res["method"]["iterations"] == 2 and res["method"]["threads"] == 1
    p = res["planners"]
    assert (p["lap_o1s1"]["steps"], p["lap_o1s2"]["steps"], p["dp_10step"]["steps"]) == (1, 2, 10)
    assert (p["lap_o1s1"]["K"], p["lap_k8"]["K"], p["lap_o1s1_k1"]["K"]) == (3, 8, 1)
    assert p["lap_o1s1"]["parameters"] == p["lap_k8"]["parameters"] > 0  # same network
    assert p["lap_k8"]["gflops_per_plan"] > p["lap_o1s1"]["gflops_per_plan"]  # counted, not looked up
    assert res["weights_check"]["lap_rebuilt_vs_shipped_max_abs_m"] <= 1e-4
    # as lap-vehicle runs them the planners cut the scene's trailing padding; the full-shape twins
    # of --compare-padding are the same modules at the spec's shapes, which cost more FLOPs
    for name in ("lap_o1s1", "lap_o1s2", "dp_10step"):
        assert p[name]["padding_check"]["cut"] and not p[f"{name}_full"]["padding_check"]["cut"], name
        assert p[f"{name}_full"]["gflops_per_plan"] > p[name]["gflops_per_plan"], name
        assert p[f"{name}_full"]["parameters"] == p[name]["parameters"], name
        assert res["ratios"][f"cost_cut_vs_full_{name}"]["of_medians"] > 0, name
    m = res["machine"]
    assert m["nproc"] >= 1 and m["cpu_model"] and m["torch"] == torch.__version__ and m["torch_threads"] == 1
    assert m["date_utc"] and m["command"].startswith("lap-bench latency")
    # The README section is rendered from this very file: its figures and provenance, nothing else.
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- lap-bench report: begin -->\nstale\n<!-- lap-bench report: end -->\noutro\n")
    assert main(["report", str(out), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("outro\n") and "stale" not in text
    assert f"| lap_o1s1 | dpm-solver-1 | 1 | 3 | {p['lap_o1s1']['gflops_per_plan']:.3f} | {res['lap_o1s1_ms']['p50']:.1f} |" in text
    assert m["command"] in text and m["date_utc"] in text


def test_report_names_what_is_wrong(tmp_path, capsys):
    from lap_bench.cli import main

    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"benchmark": "latency", "machine": {}}))
    readme = tmp_path / "README.md"
    readme.write_text("no markers\n")
    assert main(["report", str(bad)]) == 2
    assert "without the field 'method'" in capsys.readouterr().err
    bad.write_text(json.dumps({"benchmark": "bus", "throughput": [], "machine": {}}))
    assert main(["report", str(bad), "--readme", str(readme)]) == 2
    assert "no '<!-- lap-bench report: begin -->'" in capsys.readouterr().err
    assert readme.read_text() == "no markers\n"  # nothing written


@needs_artifacts
@pytest.mark.parametrize("name, steps, order, k", [("o1s1", 1, 1, 3), ("k8", 1, 1, 8)])
def test_derived_artifacts_have_the_requested_sampler(derived, scene, name, steps, order, k):
    shipped, paths = derived
    meta = read_metadata(paths[name])
    assert (meta["sampler"]["steps"], meta["sampler"]["order"], meta["num_proposals"]) == (steps, order, k)
    assert meta["noise"]["shape"][1] == k and meta["outputs"]["trajectories"]["shape"][1] == k
    assert meta["config"] == shipped.metadata["config"]
    assert meta["feature_spec_version"] == shipped.metadata["feature_spec_version"]
    art = load_planner(paths[name])  # the runtime's loader: torch.jit.load and the metadata check
    out = art.plan(scene)
    decoded = shipped.metadata["outputs"]["trajectories"]["shape"][2]  # agent slots decoded, as shipped
    assert out["trajectories"].shape == (k, decoded, 80, 4) and np.all(np.isfinite(out["trajectories"]))
    assert int(sum(p.numel() for p in art.module.parameters())) == int(sum(p.numel() for p in shipped.module.parameters()))


@needs_artifacts
def test_derived_artifact_carries_the_shipped_weights(derived, scene):
    from lap_bench.latency import parity, rebuild_lap

    shipped, paths = derived
    s = shipped.metadata["sampler"]
    assert parity(shipped, rebuild_lap(shipped, s["steps"], s["order"], shipped.num_proposals), scene) <= 1e-4
    assert parity(load_planner(paths["o1s1"]), rebuild_lap(shipped, 1, 1, 3), scene) <= 1e-4


def test_matmul_peak_is_positive():
    from lap_bench.latency import matmul_peak_gflops

    assert matmul_peak_gflops(256, repeats=2, threads=1) > 0


def test_bus_two_clients_deliver_every_frame():
    from lap_bench.bus import Hub, latency_raw, throughput

    with Hub() as hub:
        row = throughput(hub.port, 3000, 2)
        lat = latency_raw(hub.port, 20, 2)
    assert row["received"] == [3000] and row["all_delivered"]
    assert row["frames_per_s_per_receiver"] > 0
    assert lat["n"] == 20 and lat["p50_ms"] > 0


def test_loop_reads_jitter_and_cycle_times_from_a_bus_log(tmp_path):
    from lap_bench.loop import bus_figures
    from lap_vehicle.bus import Encoder

    enc = Encoder()
    lines, t = [], 100.0
    for i, dt in enumerate([0.0, 0.020, 0.021, 0.019, 0.040]):  # period errors 0, 1, 1, 20 ms
        t += dt
        lines.append(f"({t:.6f}) vcan0 100#{enc.encode('PLANNER_COMMAND', _command()).hex().upper()}")
        status = {"STATE": 1, "FALLBACK_ACTIVE": 0, "INPUTS_VALID": int(i > 0), "PLAN_REUSED": 0, "FAULT_CODE": 0,
                  "LAST_CYCLE_TIME": 40.0 + i, "DEADLINE_MISSES": 0, "PLAN_AGE": 0.1}
        lines.append(f"({t + 0.001:.6f}) vcan0 110#{enc.encode('PLANNER_STATUS', status).hex().upper()}")
    log = tmp_path / "bus.log"
    log.write_text("\n".join(lines) + "\n")
    fig = bus_figures(log)
    assert fig["setpoint_frames"] == 5 and fig["late_ticks"] == 1
    assert np.allclose(np.asarray(fig["period_errors_s"]) * 1e3, [0.0, 1.0, 1.0, 20.0], atol=1e-3)
    assert np.allclose(fig["status_cycle_times_s"], [0.041, 0.042, 0.043, 0.044])  # idle frame left out


def test_the_loops_jitter_leaves_out_the_frame_that_withdraws_the_engage_request_at_stop(tmp_path):
    from lap_bench.loop import bus_figures
    from lap_vehicle.bus import Encoder

    enc = Encoder()
    lines, t = [], 100.0
    # three frames on the 20 ms grid, then the stop frame 0.5 ms after the last (engage withdrawn)
    for dt, engage in ((0.0, 1), (0.020, 1), (0.020, 1), (0.0005, 0)):
        t += dt
        frame = enc.encode("PLANNER_COMMAND", {**_command(), "ENGAGE_REQUEST": engage, "MODE": engage})
        lines.append(f"({t:.6f}) vcan0 100#{frame.hex().upper()}")
    log = tmp_path / "bus.log"
    log.write_text("\n".join(lines) + "\n")
    fig = bus_figures(log)
    assert fig["stop_frame_left_out"] and fig["setpoint_frames"] == 3
    assert np.allclose(np.asarray(fig["period_errors_s"]) * 1e3, [0.0, 0.0], atol=1e-3)
    # an engaged frame that early is a real period error and stays in
    lines[-1] = lines[-1].replace(f"100#{frame.hex().upper()}",
                                  f"100#{enc.encode('PLANNER_COMMAND', _command()).hex().upper()}")
    log.write_text("\n".join(lines) + "\n")
    assert not bus_figures(log)["stop_frame_left_out"] and bus_figures(log)["setpoint_frames"] == 4


def _command() -> dict:
    return {"ENGAGE_REQUEST": 1, "MODE": 1, "TARGET_ACCEL": 0.0, "TARGET_CURVATURE": 0.0, "TARGET_SPEED": 5.0}


def test_train_every_stage_fp32_and_bf16(tmp_path):
    from lap_bench.cli import main

    out = tmp_path / "train.json"
    assert main(["train", "--config", "tiny", "--steps", "2", "--warmup", "1", "--amp", "both", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["stages"]) == {"vae", "vae_bf16", "teacher", "teacher_bf16", "lap", "lap_bf16"}
    for key, r in res["stages"].items():
        assert r["amp"] == ("bf16" if key.endswith("_bf16") else "fp32")
        assert r["samples_per_s"] > 0 and r["step_ms"]["p50"] > 0, key


def test_features_checks_equality_and_reports_both_builders(tmp_path):
    from lap_bench.cli import main

    out = tmp_path / "features.json"
    assert main(["features", "--set", "smoke", "--steps", "6", "--every", "3", "--repeats", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["benchmark"] == "features" and res["scenarios"] == 10 and res["snapshots"] == 20
    for key in ("uncached_ms", "cached_ms"):
        assert res[key]["n"] == 20 and res[key]["p50"] > 0, key
    assert res["lanes_per_snapshot"]["max"] >= 1
    readme = tmp_path / "README.md"
    readme.write_text("<!-- lap-bench report: begin -->\n<!-- lap-bench report: end -->\n")
    assert main(["report", str(out), "--readme", str(readme)]) == 0
    assert f"| with the LaneCache (runtime) | {res['cached_ms']['p50']:.2f} |" in readme.read_text()


def test_refine_times_both_proposal_steps_and_the_smoother_on_the_same_recorded_cycles(tmp_path):
    from lap_bench.cli import main

    out = tmp_path / "refine.json"
    assert main(["refine", "--set", "smoke", "--steps", "3", "--repeats", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["benchmark"] == "refine" and res["cycles"] == 30 and res["proposals"] >= 1
    for key in ("select_ms", "refine_ms", "refine_lite_ms", "smooth_ms"):
        assert res[key]["n"] == 30 and res[key]["p50"] > 0, key
    # the pick refined alone: its 2 paths (as drawn, kept on the road) and the lane x 4 speed profiles
    assert res["lite_candidates"] == 12 and res["candidates"] > res["lite_candidates"]
    assert res["raster_build_ms"]["n"] == 10


def test_loop_config_overrides_reach_the_runtime_config_and_bad_ones_are_named(tmp_path):
    from lap_bench.loop import _config_file, parse_overrides
    from lap_vehicle.config import ConfigError, load_config

    overrides = parse_overrides(["loop.refine_stage_guard=false", "runtime.gil_switch_interval_ms=0.25"])
    assert overrides == {"loop": {"refine_stage_guard": False}, "runtime": {"gil_switch_interval_ms": 0.25}}
    config = load_config(_config_file(tmp_path, 60.0, True, 1, overrides))
    assert config["loop"]["budget_ms"] == 60.0 and config["loop"]["refine_stage_guard"] is False
    assert config["runtime"]["gil_switch_interval_ms"] == 0.25 and config["runtime"]["torch_threads"] == 1
    with pytest.raises(ValueError, match="SECTION.KEY=VALUE"):
        parse_overrides(["refine_stage_guard=false"])
    with pytest.raises(ValueError, match="not a TOML value"):
        parse_overrides(["loop.refine=maybe"])
    with pytest.raises(ConfigError, match="refine_stage_gard: unknown key"):
        _config_file(tmp_path, 60.0, overrides=parse_overrides(["loop.refine_stage_gard=false"]))


def test_steal_time_is_read_per_cpu_from_proc_stat():
    import os

    from firmware_sim.rig.host import cpu_steal_s

    stat = ("cpu  10 0 5 100 1 0 2 30 0 0\n"
            "cpu0 5 0 2 50 1 0 1 10 0 0\n"
            "cpu1 5 0 3 50 0 0 1 20 0 0\n"
            "intr 12345\n")
    hz = os.sysconf("SC_CLK_TCK")
    assert cpu_steal_s(stat) == {"cpu0": 10 / hz, "cpu1": 20 / hz}  # the total line is not a CPU
    assert set(cpu_steal_s()) >= {"cpu0"}  # this machine's own, as lap-rig and lap-bench loop read it


def test_loop_sums_each_runs_overrun_attribution_and_says_it():
    from lap_bench.loop import attribution_text, _sum_attribution

    watchdogs = [{"overrun_attribution": {"waited": 2, "work": 1, "unknown": 0}},  # from before work_slowed
                 {"overrun_attribution": {"waited": 0, "work": 3, "unknown": 1, "work_slowed": 2}},
                 {}]  # a watchdog from before the attribution
    total = _sum_attribution(watchdogs)
    assert total == {"waited": 2, "work": 4, "unknown": 1, "work_slowed": 2}
    assert attribution_text(total).startswith("2 waited for a core") and "1 unknown" in attribution_text(total)
    assert "4 computed for longer than the budget (2 of them with inference" in attribution_text(total)
    assert "of them" not in attribution_text({"waited": 2, "work": 1, "unknown": 0})
    assert attribution_text(None) == "not recorded"


def test_loop_says_where_the_waited_misses_waited_and_who_else_ran():
    """The waited misses' split is summed and said; each thread's CPU time is summed over the
    runs by name (python-can's per-bus Notifier names and kernel-name:tid as one); the planning
    thread's waits are the median over runs of each run's p99, and the longest."""
    from lap_bench.loop import _sum_attribution, _sum_threads, _wait_spread, attribution_text, waits_text

    total = _sum_attribution([{"overrun_attribution": {"waited": 3, "work": 0, "unknown": 0, "work_slowed": 0,
                                                       "waited_queued": 1, "waited_steal": 0, "waited_blocked": 2}}])
    assert "3 waited for a core (its work fit the budget) (by the largest part of the wait: 1 on a run queue, " \
           "0 host steal, 2 blocked on the GIL or a lock)" in attribution_text(total)
    watchdogs = [{"threads": {"MainThread": {"cpu_s": 6.0, "queued_s": 0.1, "slices": 9},
                              'Notifier for bus "socketcand on vcan0@127.0.0.1:36181"': {"cpu_s": 0.25, "queued_s": 0.0},
                              "python:4875": {"cpu_s": 0.01, "queued_s": 0.0}},
                  "waits": {"cycle": {"p99_ms": 1.0, "max_ms": 3.0}, "blocked": {"p99_ms": 0.5, "max_ms": 0.8},
                            "stages": {"selection": {"p99_ms": 0.4, "max_ms": 0.7}}}},
                 {"threads": {"MainThread": {"cpu_s": 5.0, "queued_s": 0.0, "slices": 7},
                              'Notifier for bus "socketcand on vcan0@127.0.0.1:40001"': {"cpu_s": 0.5, "queued_s": 0.1},
                              "python:5001": {"cpu_s": 0.02, "queued_s": 0.0}},
                  "waits": {"cycle": {"p99_ms": 3.0, "max_ms": 18.0}, "blocked": {"p99_ms": 1.5, "max_ms": 2.0},
                            "stages": {"selection": {"p99_ms": 0.6, "max_ms": 5.7}}}},
                 {}]  # a run from before the readings
    threads = _sum_threads(watchdogs)
    assert threads == {"MainThread": {"cpu_s": 11.0, "queued_s": 0.1, "runs": 2},
                       'Notifier for bus "…"': {"cpu_s": 0.75, "queued_s": 0.1, "runs": 2},
                       "python": {"cpu_s": 0.03, "queued_s": 0.0, "runs": 2}}
    spread = _wait_spread(watchdogs)
    assert spread["cycle"] == {"p99_median_ms": 2.0, "max_ms": 18.0}
    assert spread["stage:selection"] == {"p99_median_ms": 0.5, "max_ms": 5.7}
    text = waits_text({"planning_thread_waits_ms": spread, "threads": threads})
    assert "cycle 2.00/18.00" in text and text.index("MainThread 11.0 s") < text.index('Notifier for bus "…" 0.8 s')
    assert waits_text({}) == "planning thread's waits: not recorded"


def test_the_readme_section_says_how_the_loops_misses_split():
    """`lap-bench report` renders a loop run's miss attribution beside its table (a run from
    before the attribution renders without it)."""
    from lap_bench.report import _loop

    run = json.loads((Path(__file__).resolve().parents[2] / "benchmarks/results/lap-bench/loop-s18-attribution.json").read_text())
    text = "\n".join(_loop(run, Path("loop.json")))
    split = run["overrun_attribution"]
    assert (f"Deadline misses by the planning thread's own CPU time: {split['waited']} waited for a core "
            f"(its work fit the budget), {split['work']} computed for longer than the budget.") in text
    old = {k: v for k, v in run.items() if k != "overrun_attribution"}
    assert "own CPU time" not in "\n".join(_loop(old, Path("loop.json")))


def test_loop_reports_the_runs_the_host_left_alone_beside_all_runs():
    """A run with host steal above LOW_STEAL_S is left out of `low_steal` (and only
    there): the targets stay judged on every run."""
    from lap_bench.loop import LOW_STEAL_S, _figures, low_steal_text

    def run(steal_ms, misses, period_errors_s):
        return {"scenario": "s", "outcome": "completed", "detail": "", "wall_s": 17.0, "planning_cycles": 1500,
                "steal_ms": {"cpu0": steal_ms, "cpu1": 0.0},
                "watchdog": {"cycles": 1500, "deadline_misses": misses, "longest_miss_streak": misses,
                             "stages": {"cycle": {"max_ms": 70.0}}},
                "bus": {"period_errors_s": period_errors_s, "status_cycle_times_s": [0.03, 0.04],
                        "setpoint_frames": len(period_errors_s) + 1, "late_ticks": 0}}

    noisy = run(LOW_STEAL_S * 1e3 + 1.0, 40, [0.010] * 100)
    quiet = run(LOW_STEAL_S * 1e3 - 1.0, 0, [0.0005] * 100)
    noisy["world_score"], quiet["world_score"] = 0.5, 1.0
    res = _figures([noisy, quiet], budget_ms=60.0)
    assert res["deadline_misses"] == 40 and not any(res["targets"].values())  # judged on both
    assert res["world_score_mean"] == 0.75 and res["low_steal"]["world_score_mean"] == 1.0
    q = res["low_steal"]
    assert (q["runs"], q["planning_cycles"], q["deadline_misses"]) == (1, 1500, 0)
    assert abs(q["setpoint_jitter_ms"]["p99"] - 0.5) < 1e-9  # the quiet run's frames only
    assert "the 1 of 2 runs with under 0.3 s of host steal" in low_steal_text(res)
    assert "no run had" in low_steal_text(_figures([run(5000.0, 3, [0.01] * 10)], budget_ms=60.0))


def test_loop_merges_the_setpoint_threads_own_timing_over_runs_and_says_when_a_run_lacks_it():
    from lap_bench.loop import _count_by, _sender_histogram, sender_timing_text
    from lap_vehicle.runtime.timing import DelayHistogram

    def report(*delays_s):
        histogram = DelayHistogram()
        for d in delays_s:
            histogram.add(d)
        return {"setpoints": {"send_late": histogram.to_dict(), "send_period_error": histogram.to_dict()}}

    # 99 frames on time in one run, one 3 ms late in the other: p99 over both is the on-time bin
    runs = [report(*[0.02e-3] * 99), report(3.0e-3)]
    merged = _sender_histogram(runs, "send_late")
    assert merged["n"] == 100 and merged["p99"] == pytest.approx(0.05) and merged["max"] == pytest.approx(3.0)
    text = sender_timing_text({"setpoint_send_period_error_ms": merged, "setpoint_send_late_ms": merged,
                               "setpoint_transmit": {"timer": 1, "python (no bus)": 1}})
    assert "p99 0.05 ms" in text and "max 3.00 ms" in text
    assert "timer: 1 run(s), python (no bus): 1 run(s)" in text  # how each run sent
    # a run from before the field: no merged figure rather than one over some of the runs
    assert _sender_histogram(runs + [{"setpoints": {}}], "send_late") is None
    assert sender_timing_text({"setpoint_send_period_error_ms": None}).endswith("not recorded")
    assert _count_by(w["setpoints"].get("transmit", "python") for w in [{"setpoints": {"transmit": "timer"}},
                                                                        {"setpoints": {}}]) == {"timer": 1, "python": 1}


def test_skipped_planning_deadlines_count_against_the_zero_miss_target():
    """A deadline the loop passed over without a cycle leaves no watchdog record, so it is summed
    apart (`skipped_deadlines`), fails the target as a miss would, and the README section says it."""
    from lap_bench.loop import _figures
    from lap_bench.report import _skipped

    def run(skipped):
        return {"scenario": "s", "outcome": "completed", "detail": "", "wall_s": 31.0, "planning_cycles": 1500,
                "steal_ms": {"cpu0": 0.0},
                "watchdog": {"cycles": 1500, "deadline_misses": 0, "skipped_deadlines": skipped,
                             "longest_miss_streak": 0, "stages": {"cycle": {"max_ms": 50.0}}},
                "bus": {"period_errors_s": [0.0001] * 50, "status_cycle_times_s": [0.03], "setpoint_frames": 51,
                        "late_ticks": 0}}

    clean, skipping = _figures([run(0), run(0)], budget_ms=60.0), _figures([run(0), run(7)], budget_ms=60.0)
    target = "0 deadline misses over >= 3000 planning cycles, budget 60 ms"
    assert clean["targets"][target] and clean["skipped_deadlines"] == 0
    assert skipping["skipped_deadlines"] == 7 and not skipping["targets"][target]
    assert [r["skipped_deadlines"] for r in skipping["per_run"]] == [0, 7]
    assert "skipped, counted against the zero-miss target): A 7, B 0." in _skipped([("A", skipping), ("B", clean)])
    assert _skipped([("", {"deadline_misses": 0})]) == ""  # a run from before it was recorded
