"""Why the refinement chose what it chose, cycle by cycle, on a recorded HIL drive.

Replays a run directory's bus log (`bus.log` + `scenario.json.gz`, as the HIL tests and
`lap-rig` leave them) through the runtime, on the ECU's clock (VEHICLE_STATE count x 10 ms,
`BusLog.on_ecu_clock`), so a lock-step log, whose timestamps are the hub's relay times, replays
on simulated time too. For every cycle that refined it prints the ego's speed, the accel command
sent, the chosen candidate (proposal or the route's lane, speed profile, score) and, for the best
candidate of each speed profile, the terms its score is made of (`RefinedChoice.terms`) and its
speeds 0.1 / 0.5 / 1 / 2 / 3 / 5 s out. Open loop: the runtime sees the recorded inputs, so with
another `--model` the choices differ while the drive does not.

    python benchmarks/refine_trace.py /tmp/hil/test_driving_scenario_hub_stop0 [--model FILE] \
        [--from 1.0 --to 3.0] [--every 5]

This is how the v6w candidate's rig failures were traced (2026-12-20, RESULTS.md's fourth
addendum): on the green turn (left_turn-4000002) every model profile failed the comfort term
(-20 to -50 m/s^2 at 7 s, where the re-timed path is held at its end), so brake1.5 won; toward
the red every profile followed the model's early braking.
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_sim.rig.buslog import BusLog  # noqa: E402
from lap_vehicle.cli import _components, _load_planner, drive_log  # noqa: E402
from lap_vehicle.config import load_config  # noqa: E402
from lap_vehicle.mapfile import load_map  # noqa: E402
from lap_vehicle.runtime.refine import LANE_PROPOSAL, SPEEDS  # noqa: E402
from lap_vehicle.runtime.selection import DT, path_segments  # noqa: E402
from lap_vehicle.runtime.timing import FakeClock  # noqa: E402

SPEED_SAMPLES_S = (0.1, 0.5, 1.0, 2.0, 3.0, 5.0)  # [s] where a candidate's speed is shown


def speeds_at(xy: np.ndarray) -> np.ndarray:
    """[m/s] a candidate's speed at SPEED_SAMPLES_S, from its [T, 2] ego-frame positions."""
    seg, _ = path_segments(xy[None])
    v = np.linalg.norm(seg[0], axis=-1) / DT
    return v[[int(round(t / DT)) - 1 for t in SPEED_SAMPLES_S]]


def describe(choice, i: int) -> str:
    terms = choice.terms  # always set by refine_stages
    flags = " ".join(f"{name}={int(terms[name][i])}" for name in ("collision", "offroad", "too_close", "ttc_bad",
                                                                   "comfort"))
    source = "lane" if choice.proposal[i] == LANE_PROPOSAL else f"p{choice.proposal[i]}"
    return (f"{source:>4} {choice.speed[i]:<8} score {choice.scores[i]:.3f} progress "
            f"{terms['progress'][i]:.2f} {flags} "
            f"v {np.array2string(speeds_at(choice.candidates[i]), precision=2)}")


def trace(run: Path, model: Path, t_from: float, t_to: float, every: int) -> int:
    warnings.filterwarnings("ignore", message=".*TorchScript.*deprecated.*")
    log = BusLog.load(run / "bus.log").on_ecu_clock()
    frames = [can.Message(timestamp=f.t, arbitration_id=f.can_id, data=f.data, is_extended_id=False)
              for f in log.frames]
    if not frames:
        print(f"{run / 'bus.log'}: no frames", file=sys.stderr)
        return 1
    config = load_config(None)
    map_context, _ = load_map(str(run / "scenario.json.gz"), None)
    _, plan = _load_planner(model, config, config["runtime"]["seed"])
    clock = FakeClock(frames[0].timestamp)
    inputs, stream, _, loop = _components(config, clock, None, plan, map_context)
    seen = {"cycles": 0, "last": None}

    def on_plan(t: float, record) -> None:
        choice = loop.last_refined
        if choice is None or choice is seen["last"]:
            return  # this cycle did not refine (picked, or not engaged yet)
        seen["last"] = choice
        seen["cycles"] += 1
        if not (t_from <= t <= t_to) or (seen["cycles"] - 1) % every:
            return
        state = inputs.latest("VEHICLE_STATE").values
        print(f"t {t:6.2f} s  v {state['SPEED']:5.2f} m/s  a {state['ACCEL']:5.2f} m/s^2  "
              f"command {stream.last_command[0]:5.2f} m/s^2  stop lines {choice.stop_lines}")
        print(f"   chosen  {describe(choice, choice.index)}")
        for name in SPEEDS:
            rows = [i for i, s in enumerate(choice.speed) if s == name]
            best = max(rows, key=lambda i: choice.scores[i])
            print(f"   best    {describe(choice, best)}")

    drive_log(frames, clock, inputs, stream, loop, on_plan=on_plan)
    print(f"{seen['cycles']} refined cycles replayed from {run / 'bus.log'} with {model}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a HIL run directory with bus.log and scenario.json.gz")
    p.add_argument("--model", type=Path, default=Path("model/artifacts/lap.pt"))
    p.add_argument("--from", dest="t_from", type=float, default=0.0, help="[s] ECU clock")
    p.add_argument("--to", dest="t_to", type=float, default=float("inf"), help="[s] ECU clock")
    p.add_argument("--every", type=int, default=1, help="print every N-th refined cycle")
    args = p.parse_args(argv)
    return trace(args.run, args.model, args.t_from, args.t_to, max(1, args.every))


if __name__ == "__main__":
    sys.exit(main())
