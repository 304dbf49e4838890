"""The fixed-budget planning loop: one `step()` is exactly one 10 Hz cycle.

    inputs (RX cache) → tracker → scene snapshot → features → planner (K proposals)
      → selection → ruckig smoothing → setpoint stream

Degradation policy (DESIGN.md, timing):
- a cycle that overruns its budget, or whose plan is invalid, is a miss: the plan is discarded
  (it was made from old inputs) and the previous plan keeps running, time-shifted, while it is
  younger than `max_plan_age_s` (state DEGRADED, PLAN_REUSED on the bus);
- `misses_to_safe_stop` consecutive misses, a plan too old to reuse, or a stale or invalid input
  switch to a jerk-limited safe-stop trajectory (state SAFE_STOP, FALLBACK_ACTIVE);
- the next on-time plan with valid inputs recovers to ACTIVE without disengaging;
- the runtime requests engagement only while every input is valid and the ECU is ready.
The clock is injectable; with a FakeClock the whole loop is deterministic.
"""
from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..features import LaneCache, build_features
from ..features.snapshot import LIGHT_YELLOW, EgoState, LanePolyline, SceneSnapshot, StaticObject
from .inputs import REQUIRED_INPUTS, InputCache
from .refine import REFINE_STAGES, RefinedChoice, RoutePath, lane_signals, refine_stages, standing
from .selection import DrivableIndex, select_proposal
from .setpoints import (MODE_DRIVE, MODE_OFF, MODE_SAFE_STOP, STATE_ACTIVE, STATE_DEGRADED,
                        STATE_SAFE_STOP, STATE_STANDBY, PlannerStatus, SetpointStream)
from .smoothing import (SmoothedTrajectory, SmoothStatus, TrajectorySmoother, VehicleNow,
                        safe_stop_trajectory)
from .timing import PLANNING_PERIOD_S, Clock, ThreadTimes, ThreadTimesReader
from .tracking import MultiObjectTracker, detections_from_ego_frame
from .watchdog import MISS_MODEL_ERROR, MISS_OVERRUN, CycleRecord, LatencyWatchdog

# PLANNER_STATUS.FAULT_CODE values (DBC value table).
FAULT_NONE, FAULT_STALE_VEHICLE_STATE, FAULT_STALE_EGO_POSE, FAULT_STALE_OBJECTS = 0, 1, 2, 3
FAULT_E2E, FAULT_INVALID_INPUT, FAULT_DEADLINE_MISSES, FAULT_MODEL_ERROR, FAULT_ECU_NOT_READY = 4, 5, 6, 7, 8
FAULT_PLAN_REJECTED = 9  # the smoother found no trajectory within the limits for the plan
_STALE_FAULT = {"VEHICLE_STATE": FAULT_STALE_VEHICLE_STATE, "EGO_POSE": FAULT_STALE_EGO_POSE,
                "OBJECT_LIST_HEADER": FAULT_STALE_OBJECTS, "ECU_STATUS": FAULT_ECU_NOT_READY}
ECU_STANDBY, ECU_ENGAGED, ECU_SAFE_STOP = 1, 2, 3
ECU_REASON_COMMAND_TIMEOUT = 2  # ECU_STATUS.REASON value table
PLAN_DT = 0.1  # [s] the model's waypoint spacing
# How a cycle's plan was chosen (PlanningLoop._choose).
CHOSE_REFINED, CHOSE_LITE, CHOSE_PICKED = "refined", "lite", "picked"

# features → [K, T, >=2] ego-frame future ego positions (x, y, ...), first row 0.1 s ahead.
PlanFn = Callable[[dict], np.ndarray]


@dataclass
class LoopConfig:
    budget_s: float = 0.060  # [s] a plan later than this after the cycle start is a miss
    max_plan_age_s: float = 1.0  # [s] oldest plan that may still be executed
    misses_to_safe_stop: int = 5  # consecutive misses: half a second of stale plans
    auto_engage: bool = True  # request engagement as soon as everything is valid (bench rigs)
    safe_stop_decel: float = -3.0  # [m/s^2]
    safe_stop_jerk: float = 2.5  # [m/s^3]
    # Refine the model's proposals against the map and the tracks (the paper's "w/ refine.",
    # runtime/refine.py) instead of only picking the best of them.
    refine: bool = True
    # Refinement starts only while this much of the budget is left (its p99, 29.7 ms in
    # `lap-bench refine` since the route's lane and the lane forecasts, plus smoothing's, about
    # 9 ms, and a margin for load, on the 2-core bench; 30 ms before them, and then the flood HIL
    # test had one overrun); later in the cycle the best proposal is only picked (counted as
    # refine_skipped), so refining never costs a deadline.
    refine_reserve_s: float = 0.045
    # Adaptive reserve: once `refine_cost_samples` refined cycles are on record, the reserve is
    # `refine_reserve_margin` x the longest refinement + smoothing of the last
    # `refine_cost_window` of them (at least `refine_reserve_min_s`), so it follows what this
    # scene costs on this machine. With the fixed 45 ms, a 2-core bench whose inference ran at
    # 25-32 ms skipped refinement in 59 % of the smoke set's cycles at 80 ms, though no cycle came
    # near the budget, and the learned planner alone left the road in two of the ten runs
    # (docs/performance.md, 2026-12-18). The window is the longest of 5 s of refining: the
    # scene's slow cycles, not a spike of the host, which no reserve predicts.
    refine_reserve_adaptive: bool = True
    refine_reserve_margin: float = 1.15
    refine_reserve_min_s: float = 0.005
    refine_cost_window: int = 50
    refine_cost_samples: int = 3
    # Cost probes: a cycle that only picked because too little of its budget was left times a
    # refinement of its own proposals once its plan is out, in the slack before the next cycle
    # (when that slack holds the reserve), and records the cost; the result is discarded. The
    # reserve learns only from what it measures: without probes, at a 60 ms budget the fixed
    # 45 ms never let the first refinement start, so the vehicle never refined at all, and once a
    # crowded scene had raised the reserve, a cheaper scene after it never brought it down.
    # A cycle whose light refinement did not finish (its gate said no, or the stage guard
    # stopped it) times one the same way, after the whole refinement's probe, where the slack
    # still holds the light reserve: at 60 ms a crowded scene otherwise kept the light reserve at
    # its 25 ms start value, finished one light refinement in 80 cycles and drove raw picks into
    # cars and off the road (`lap-bench loop`, 2026-12-24); refine_lite_probe switches that part.
    refine_probe: bool = True
    refine_lite_probe: bool = True
    period_s: float = PLANNING_PERIOD_S  # [s] cycle start to cycle start: the probe ends before the next
    # Stage guard: a refinement under way goes on to its next stage (refine.REFINE_STAGES) only
    # while refine_reserve_margin x that stage's longest recorded cost still fits the budget with
    # what must follow it: the pick reserve (after any stage but the last, the cycle may still
    # have to fall back), or after the last stage its plan's smoothing; otherwise it stops there
    # and the cycle picks the best proposal (counted as refine_abandoned). The start gate (refine_reserve) predicts a whole refinement
    # from the past 5 s; a host that slows down within a scene outruns that prediction (on the
    # 2-core bench inference went from 22 to 33 ms p50 in one stretch of a run, and 5 of 7
    # misses came there, 2026-12-18), and the guard still ends the cycle inside its budget.
    refine_stage_guard: bool = True
    # [s] what falling back costs, picking a proposal and smoothing it, until 3 cycles that picked
    # were timed; then refine_reserve_margin x the longest of the last refine_cost_window.
    pick_reserve_s: float = 0.012
    # Light refinement: a cycle too late for the whole refinement (the start gate or the stage
    # guard) picks the best proposal, and then refines that one only (as drawn and kept on the
    # road, and the route's lane, with their speed and braking profiles: 12 candidates against
    # 28) while this much of the budget is left, or once
    # refine_cost_samples were timed refine_reserve_margin x the longest light refinement +
    # smoothing of the last refine_cost_window; its stages are guarded as the whole's, with only
    # the smoothing after them (the pick to fall back on is made). Why: on a host whose inference
    # ran at 28 ms, crowded_low_speed skipped refinement in 38 of its 86 cycles and the picks
    # drove into three parked cars (./run.sh, 2026-12-24): a pick has neither a brake nor a path
    # back onto the road to offer, the light refinement has both. The lane stays a path: without
    # it the light refinement stood still in start_from_stop and left the road in merge, where
    # the model's own paths lead nowhere (docs/performance.md, 2026-12-24). Its reserve learns
    # only from light refinements that ran; one stuck above what a cycle leaves means picking,
    # as without it.
    refine_lite: bool = True
    refine_lite_reserve_s: float = 0.025
    # With the stage guard on, the light refinement's start gate is refine_reserve_margin x its
    # *median* recent cost (+ smoothing), not the longest: the guard already bounds every stage by
    # its longest cost, and a light one stopped there costs no deadline (its pick is made). Why:
    # the longest gate left it only the band between the two reserves; in crowded_low_speed on a
    # host whose inference ran at 30-36 ms, 242 of the 455 cycles that did not refine whole drove
    # the raw pick (mean world score 0.43 over 6 runs, 2026-12-24), where a light refinement in
    # nearly every such cycle scored 0.94 with no miss (docs/performance.md). Without the guard
    # the gate is the only bound, so it stays the longest.
    refine_lite_gate_median: bool = True
    # Trajectory stitching: a plan starts from the previous plan's commanded acceleration and
    # curvature at the cycle start, not from the measured ones, which lag the command by the
    # actuators' delay and time constant (0.24 s longitudinal, 0.13 s steering on the rig). From
    # the measured state every plan re-started behind the command, each ramped only one jerk-
    # or rate-limited 0.1 s ahead of it, and on the rig the commanded curvature stayed at a
    # quarter of a curve's (curvy_road, 2026-12-17). Where the measured state is further than
    # these from the command (an ECU limiter, a take-over), it is the start, as Apollo's
    # planner falls back to the measured state when the vehicle left the trajectory.
    stitch: bool = True
    stitch_max_accel_error: float = 1.5  # [m/s^2]
    stitch_max_curvature_error: float = 0.02  # [1/m]
    # Engagement needs an object list this fresh; once engaged, a silent sensor is tolerated up
    # to the input cache's (longer) object-list timeout while the tracks coast.
    engage_max_object_age_s: float = 0.15
    # An ECU safe stop caused only by a gap in our command stream hands control back within
    # 0.3 s once the stream has re-qualified (docs/ecu.md, "Transient command loss"), but only
    # while we keep requesting. Keep the request this long (window + one 10 Hz ECU_STATUS
    # period), then withdraw it so the ECU can settle in STANDBY at standstill.
    ecu_resume_hold_s: float = 0.4
    # Between cycles the real-time loop tracks each sensor cycle as it completes (on the planning
    # thread's idle time, `track_between_cycles`), not all of them at the next cycle's start: the
    # tracker sees the same cycles in the same order, so its tracks are the same, and the cycle
    # starts with (almost) nothing left to track. Why: in crowded_low_speed tracking took 5.4 ms
    # at the median and up to 15 ms of every cycle's budget (1.7 sensor cycles per planning
    # cycle, about 25 tracks; `lap-bench loop`, 2026-12-24). It stops this long before the next
    # cycle's start, or refine_reserve_margin x its longest recent pass once
    # refine_cost_samples were timed, so a pass never delays a cycle.
    track_between_cycles: bool = True
    track_reserve_s: float = 0.005


@dataclass
class MapContext:
    lanes: list[LanePolyline] = field(default_factory=list)
    route_lane_ids: list = field(default_factory=list)
    static_objects: list[StaticObject] = field(default_factory=list)
    drivable_areas: list = field(default_factory=list)  # [N, 2] m polygons beyond the lanes (junctions)


class PlanningLoop:
    def __init__(self, clock: Clock, inputs: InputCache, planner: PlanFn, map_context: MapContext,
                 stream: SetpointStream, watchdog: LatencyWatchdog, config: LoopConfig | None = None,
                 tracker: MultiObjectTracker | None = None,
                 smoother: TrajectorySmoother | None = None,
                 features: Callable[[SceneSnapshot], dict] | None = None,
                 thread_times: Callable[[], ThreadTimes] | None = None,
                 steal_clock: Callable[[], float] | None = None):
        self.clock = clock
        # The planning thread's own CPU time, run-queue time and wake-ups (ThreadTimesReader): a
        # cycle's wall time minus its CPU time is the time the thread did not compute, and these
        # say where that went, per stage. Injectable so the attribution is tested
        # deterministically; `steal_clock` [s] is the host's steal on the planning thread's CPU
        # (HostStealReader; nan: not pinned, or unknown).
        self.thread_times = thread_times or ThreadTimesReader()
        self.steal_clock = steal_clock or (lambda: math.nan)
        self.inputs = inputs
        self.planner = planner
        self.map = map_context
        self.stream = stream
        self.watchdog = watchdog
        self.config = config or LoopConfig()
        self.tracker = tracker or MultiObjectTracker()
        self.smoother = smoother or TrajectorySmoother()
        # one map per loop: its lanes are cut and resampled once, not every cycle
        self.features = features or functools.partial(build_features, lane_cache=LaneCache())
        self.drivable = DrivableIndex(map_context.lanes, map_context.drivable_areas)
        self.route = RoutePath(map_context.lanes, map_context.route_lane_ids)  # refinement's lane path
        if self.config.refine:
            self.drivable.prepare()  # at start-up, not in the first planning cycle's budget
        self.last_refined: RefinedChoice | None = None  # last cycle's refinement (config.refine)
        self.refine_skipped = 0  # cycles that only picked a proposal: too little budget left to refine
        self.refine_costs: deque = deque(maxlen=self.config.refine_cost_window)  # [s] refine + smoothing
        self.refine_probes = 0  # refinements timed after a cycle that only picked (LoopConfig.refine_probe)
        self._probe: Callable[[], object] | None = None  # the refinement this cycle skipped (refine_stages), to time
        self._lite_probe: Callable[[], object] | None = None  # the light refinement this cycle did not finish
        self.lite_probes = 0  # light refinements timed after such a cycle
        # [s] each refinement stage's recent costs, for the stage guard (LoopConfig.refine_stage_guard)
        self.stage_costs: dict[str, deque] = {name: deque(maxlen=self.config.refine_cost_window)
                                              for name in REFINE_STAGES}
        self.pick_costs: deque = deque(maxlen=self.config.refine_cost_window)  # [s] pick + smoothing
        self.smooth_costs: deque = deque(maxlen=self.config.refine_cost_window)  # [s] a refined plan's smoothing
        self.refine_abandoned = 0  # refinements stopped by the stage guard; those cycles picked
        self.lite_refined = 0  # cycles whose plan is the light refinement's (LoopConfig.refine_lite)
        self.lite_abandoned = 0  # light refinements stopped by the stage guard; those cycles picked
        self.lite_costs: deque = deque(maxlen=self.config.refine_cost_window)  # [s] light refine + smoothing
        self.lite_stage_costs: dict[str, deque] = {name: deque(maxlen=self.config.refine_cost_window)
                                                   for name in REFINE_STAGES}
        self._pick_s = 0.0  # [s] this cycle's pick, when it picked
        self._lite_s = 0.0  # [s] this cycle's light refinement, when it ran
        self._cycle_refine: dict[str, float] = {}  # [s] this cycle's refinement stages, for its record
        self._cycle_lite: dict[str, float] = {}  # [s] this cycle's light refinement stages
        self.tracked_between = 0  # tracking passes between cycles (track_between_cycles)
        self.between_costs: deque = deque(maxlen=self.config.refine_cost_window)  # [s] those passes
        self.signal_cycles = 0  # cycles that had at least one fresh SIGNAL_STATE
        self.stitched = 0  # plans started from the commanded state (config.stitch)
        self.stitch_fallbacks = 0  # plans started from the measured state: it was too far from the command
        self.index = 0
        self.state = STATE_STANDBY
        self.trajectory: SmoothedTrajectory | None = None
        self.plan_map_xy: np.ndarray | None = None  # [T, 2] selected plan, map frame (for logs)
        self.miss_streak = 0
        self.engaged = False  # whether we are requesting engagement
        self.fault = FAULT_NONE
        self.model_errors = 0
        self.ecu_timeout_since: float | None = None  # first cycle that saw the ECU's COMMAND_TIMEOUT stop

    # --- helpers -------------------------------------------------------------------------------
    def _vehicle_now(self) -> VehicleNow | None:
        state = self.inputs.latest("VEHICLE_STATE")
        if state is None:
            return None
        v = state.values
        return VehicleNow(v["SPEED"], v["ACCEL"], v["CURVATURE"])

    def _plan_start(self, now: float, vehicle: VehicleNow) -> VehicleNow:
        """Where this cycle's plan starts: the commanded state (stitched) or the measured one."""
        previous = self.trajectory
        ecu = self.inputs.latest("ECU_STATUS")
        following = ecu is not None and int(ecu.values["STATE"]) == ECU_ENGAGED
        if not (self.config.stitch and previous is not None and self.engaged and following
                and self.state in (STATE_ACTIVE, STATE_DEGRADED)):
            return vehicle
        commanded = previous.state_at(now, vehicle.speed)
        if abs(commanded.accel - vehicle.accel) > self.config.stitch_max_accel_error \
                or abs(commanded.curvature - vehicle.curvature) > self.config.stitch_max_curvature_error:
            self.stitch_fallbacks += 1
            return vehicle
        self.stitched += 1
        return commanded

    def _snapshot(self, now: float, vehicle: VehicleNow) -> SceneSnapshot:
        pose = self.inputs.latest("EGO_POSE").values
        dynamics = self.inputs.latest("VEHICLE_DYNAMICS")
        yaw_rate = dynamics.values["YAW_RATE"] if dynamics else vehicle.speed * vehicle.curvature
        lat_accel = dynamics.values["LAT_ACCEL"] if dynamics else vehicle.speed ** 2 * vehicle.curvature
        steer = dynamics.values["STEER_ANGLE"] if dynamics else 0.0
        ego = EgoState(x=pose["X"], y=pose["Y"], heading=pose["HEADING"], vx=vehicle.speed, vy=0.0,
                       ax=vehicle.accel, ay=lat_accel, steer=steer, yaw_rate=yaw_rate)
        # The signal states on the bus now: the lanes they name carry them into the features (the
        # model was trained with them) and the refinement's stop lines; every other lane, and a
        # lane whose state went stale, is unknown. The geometry arrays are the map's own, so the
        # features' lane cache still serves them.
        signals = self.inputs.signal_states()
        lanes = self.map.lanes
        if signals:
            self.signal_cycles += 1
            lanes = [replace(lane, traffic_light=signals[lane.id]) if lane.id in signals else lane
                     for lane in lanes]
        return SceneSnapshot(timestamp=now, ego=ego, agents=self.tracker.agent_histories(now),
                             lanes=lanes, route_lane_ids=self.map.route_lane_ids,
                             static_objects=self.map.static_objects)

    def _choose(self, proposals: np.ndarray, snapshot: SceneSnapshot, vehicle: VehicleNow,
                cycle_start: float) -> tuple[np.ndarray, str]:
        """([T, 2] the plan to smooth, how it was chosen: CHOSE_REFINED, CHOSE_LITE or
        CHOSE_PICKED). With `refine`: its best refined variant when the cycle still has
        `refine_reserve()` of its budget left; later, the best proposal picked and, with
        `refine_lite` while `lite_reserve()` is left, that proposal refined alone (with the lane)."""
        ego = snapshot.ego
        in_time = self.clock.now() - cycle_start <= self.config.budget_s - self.refine_reserve()
        # A signal that went dark holds the ego like a yellow: it stops where it comfortably can.
        signals = {**{lane_id: LIGHT_YELLOW for lane_id in self.inputs.dark_signals()}, **lane_signals(snapshot.lanes)}

        def stages_now(candidate_proposals=proposals):
            return refine_stages(candidate_proposals, snapshot.agents, self.drivable, (ego.x, ego.y), ego.heading,
                                 vehicle.speed, vehicle.accel, previous=self.last_refined,
                                 static_objects=snapshot.static_objects, route=self.route, signals=signals)

        cfg = self.config
        if cfg.refine and in_time:
            choice = self._run_stages(stages_now(), cycle_start if cfg.refine_stage_guard else None,
                                      self._cycle_refine)
            if choice is not None:
                self.last_refined = choice
                return choice.candidates[choice.index], CHOSE_REFINED
            self.refine_abandoned += 1
        elif cfg.refine:
            self.refine_skipped += 1
        if cfg.refine and cfg.refine_probe and cfg.refine_reserve_adaptive:
            self._probe = stages_now  # it was skipped or stopped: time it once the plan is out
        # Picking: a red's stop line still stands in the way, as a car would.
        t = self.clock.now()
        stop_lines = standing(self.route.signal_stops(signals, (ego.x, ego.y), ego.heading, vehicle.speed))
        choice = select_proposal(proposals, [*snapshot.agents, *stop_lines], self.drivable, (ego.x, ego.y),
                                 ego.heading, static_objects=snapshot.static_objects)
        self._pick_s = self.clock.now() - t
        picked = proposals[choice.index:choice.index + 1]
        if cfg.refine and cfg.refine_lite \
                and self.clock.now() - cycle_start <= cfg.budget_s - self.lite_reserve():
            t = self.clock.now()
            lite = self._run_stages(stages_now(picked), cycle_start if cfg.refine_stage_guard else None,
                                    self._cycle_lite, lite=True)
            self._lite_s = self.clock.now() - t
            if lite is not None:
                self.lite_refined += 1
                self.last_refined = lite
                return lite.candidates[lite.index], CHOSE_LITE
            self.lite_abandoned += 1
        if cfg.refine and cfg.refine_lite and cfg.refine_probe and cfg.refine_lite_probe and cfg.refine_reserve_adaptive:
            self._lite_probe = lambda: stages_now(picked)  # not finished: time one once the plan is out
        return proposals[choice.index, :, :2], CHOSE_PICKED

    def _run_stages(self, stages, cycle_start: float | None, spent: dict | None = None,
                    lite: bool = False) -> RefinedChoice | None:
        """Run a refinement (refine_stages) stage by stage, recording each stage's cost (also into
        `spent`, by stage name, when given; a `lite` one's apart). With `cycle_start`, stop before
        a stage that may not leave the budget what must follow it (the stage guard) and return None."""
        clock = self.clock
        spent = {} if spent is None else spent
        costs = self.lite_stage_costs if lite else self.stage_costs
        try:
            stage = next(stages)
            while True:
                if cycle_start is not None and not self._stage_fits(stage, cycle_start, lite):
                    return None
                t = clock.now()
                try:
                    following = next(stages)
                except StopIteration as done:
                    spent[stage] = clock.now() - t
                    costs[stage].append(spent[stage])
                    return done.value
                spent[stage] = clock.now() - t
                costs[stage].append(spent[stage])
                stage = following
        finally:
            stages.close()

    def _stage_fits(self, stage: str, cycle_start: float, lite: bool = False) -> bool:
        """Whether `stage` (margin x its longest recorded cost) still fits the budget with what
        must follow it: a fall-back pick, or after the last stage (and after every stage of a
        `lite` one, whose pick is made) the plan's smoothing. A stage with fewer than
        refine_cost_samples costs on record passes (a light one's, the whole's costs first): the
        start gate's fixed reserve covers the first refinements."""
        cfg, costs = self.config, (self.lite_stage_costs if lite else self.stage_costs)[stage]
        if lite and len(costs) < cfg.refine_cost_samples:
            # the whole refinement's stage, over three proposals, costs at least as much: its costs
            # bound the light one's until it has its own (on a host at a third of its speed the
            # first light refinements ran up to 30 ms, over the 25 ms they started with)
            costs = self.stage_costs[stage]
        if len(costs) < cfg.refine_cost_samples:
            return True
        after = self._learned(self.smooth_costs, self.pick_reserve()) if lite or stage == REFINE_STAGES[-1] \
            else self.pick_reserve()
        return self.clock.now() - cycle_start + cfg.refine_reserve_margin * max(costs) + after <= cfg.budget_s

    def lite_reserve(self) -> float:
        """[s] the budget that must be left for the light refinement to start (LoopConfig.refine_lite)."""
        cfg = self.config
        if not cfg.refine_reserve_adaptive:
            return cfg.refine_lite_reserve_s
        typical = cfg.refine_stage_guard and cfg.refine_lite_gate_median  # the guard bounds the tail
        return self._learned(self.lite_costs, cfg.refine_lite_reserve_s, np.median if typical else max)

    def pick_reserve(self) -> float:
        """[s] the budget a cycle keeps to pick a proposal and smooth it (LoopConfig.pick_reserve_s)."""
        return self._learned(self.pick_costs, self.config.pick_reserve_s)

    def _learned(self, costs: deque, fallback: float, statistic=max) -> float:
        """[s] refine_reserve_margin x `statistic` (the longest, by default) of `costs` once
        refine_cost_samples are on record; `fallback` before that."""
        cfg = self.config
        return cfg.refine_reserve_margin * float(statistic(costs)) if len(costs) >= cfg.refine_cost_samples else fallback

    def _probe_refinement(self, cycle_start: float, smoothing_s: float) -> None:
        """Time the refinement this cycle skipped, after its plan went out, if the time to the next
        cycle holds the reserve; record refine + this cycle's smoothing, as a refined cycle does."""
        run, self._probe = self._probe, None
        if run is not None and self.clock.now() - cycle_start + self.refine_reserve() <= self.config.period_s:
            t = self.clock.now()
            self._run_stages(run(), None)  # only its cost: this cycle's plan is already on the bus
            self.refine_costs.append(self.clock.now() - t + smoothing_s)
            self.refine_probes += 1
        run, self._lite_probe = self._lite_probe, None
        # its longest cost, not the start gate's median: a probe must end before the next cycle
        lite_slack = self._learned(self.lite_costs, self.config.refine_lite_reserve_s)
        if run is not None and self.clock.now() - cycle_start + lite_slack <= self.config.period_s:
            t = self.clock.now()
            self._run_stages(run(), None, lite=True)  # its stage costs too, for its stage guard
            self.lite_costs.append(self.clock.now() - t + smoothing_s)
            self.lite_probes += 1

    def refine_reserve(self) -> float:
        """[s] the budget that must be left for refinement to start (LoopConfig, refine_reserve_*)."""
        cfg = self.config
        if not cfg.refine_reserve_adaptive or len(self.refine_costs) < cfg.refine_cost_samples:
            return cfg.refine_reserve_s
        return max(cfg.refine_reserve_min_s, cfg.refine_reserve_margin * max(self.refine_costs))

    def track_between_cycles(self, next_start: float, cycle_ready) -> None:
        """Until `next_start` [s, this loop's clock] less the tracking reserve, track each sensor
        cycle as it completes (`cycle_ready`: the input cache's `object_cycle_ready` event, or
        anything with its `wait(timeout) -> bool`), so the next cycle finds them tracked
        (LoopConfig.track_between_cycles)."""
        while True:
            left = next_start - self.clock.now() - self._learned(self.between_costs, self.config.track_reserve_s)
            if left <= 0 or not cycle_ready.wait(left):
                return
            t = self.clock.now()
            self._track()
            self.between_costs.append(self.clock.now() - t)
            self.tracked_between += 1

    def _track(self) -> None:
        for cycle in self.inputs.take_object_cycles():
            if cycle.ego_pose is None:
                continue
            pose = cycle.ego_pose
            detections = detections_from_ego_frame(cycle.objects, pose["X"], pose["Y"], pose["HEADING"])
            self.tracker.step(cycle.rx_time - cycle.latency, detections)

    def _ecu_may_resume(self, ecu_state: int, ecu_reason: int) -> bool:
        if not (self.engaged and ecu_state == ECU_SAFE_STOP and ecu_reason == ECU_REASON_COMMAND_TIMEOUT):
            self.ecu_timeout_since = None
            return False
        now = self.clock.now()
        if self.ecu_timeout_since is None:
            self.ecu_timeout_since = now
        return now - self.ecu_timeout_since <= self.config.ecu_resume_hold_s

    def _publish(self, inputs_valid: bool, reused: bool) -> None:
        ecu = self.inputs.latest("ECU_STATUS")
        ecu_state = int(ecu.values["STATE"]) if ecu else 0
        ecu_reason = int(ecu.values["REASON"]) if ecu else 0
        may_resume = self._ecu_may_resume(ecu_state, ecu_reason)  # always: it also ends a hold
        ecu_ready = ecu_state in (ECU_STANDBY, ECU_ENGAGED) or may_resume
        if not ecu_ready or self.trajectory is None or not self.config.auto_engage:
            # An ECU in SAFE_STOP returns to STANDBY only once the request is withdrawn.
            self.engaged = False
        elif inputs_valid and (self.engaged or self.inputs.age("OBJECT_LIST_HEADER")
                               <= self.config.engage_max_object_age_s):
            self.engaged = True
        # Otherwise (inputs invalid, ECU ready) engagement stays as it was: never newly
        # requested on invalid inputs, and a running safe stop is driven to the end, not dropped.
        mode = MODE_SAFE_STOP if self.state == STATE_SAFE_STOP else (MODE_DRIVE if self.engaged else MODE_OFF)
        last = self.watchdog.last.total * 1e3 if self.watchdog.last else 0.0
        self.stream.update(self.trajectory, PlannerStatus(
            state=self.state, engage_request=self.engaged, mode=mode,
            fallback_active=self.state == STATE_SAFE_STOP, inputs_valid=inputs_valid,
            plan_reused=reused, fault_code=self.fault, last_cycle_time_ms=min(last, 655.0),
            deadline_misses=self.watchdog.deadline_misses))

    def _enter_safe_stop(self, now: float, vehicle: VehicleNow | None) -> None:
        if self.state == STATE_SAFE_STOP and self.trajectory is not None:
            return  # keep the stop already running: restarting it would break the jerk limit
        accel, curvature, speed = self.stream.last_command
        start = vehicle if vehicle is not None else VehicleNow(speed, accel, curvature)
        if self.trajectory is not None and self.engaged:
            # Continue from what we were commanding, so the profile is continuous.
            start = VehicleNow(max(start.speed, 0.0), accel, curvature)
        self.trajectory = safe_stop_trajectory(start, start_time=now,
                                               decel=self.config.safe_stop_decel,
                                               jerk=self.config.safe_stop_jerk)
        self.state = STATE_SAFE_STOP

    # --- one cycle -----------------------------------------------------------------------------
    def step(self) -> CycleRecord:
        clock = self.clock
        start = clock.now()
        self._cycle_times, self._cycle_steal = self.thread_times(), self.steal_clock()
        self._stage_times: dict[str, ThreadTimes] = {}
        self._cycle_refine, self._cycle_lite = {}, {}
        stages: dict[str, float] = {}
        ages = [self.inputs.age(name) for name in REQUIRED_INPUTS]
        stages["input_age"] = max(a for a in ages) if all(math.isfinite(a) for a in ages) else float("nan")
        t, times = clock.now(), self.thread_times()
        self._track()
        self._timed(stages, "tracking", t, times)
        vehicle = self._vehicle_now()
        stale = self.inputs.stale()
        if stale or vehicle is None:
            self.fault = _STALE_FAULT.get(stale[0], FAULT_INVALID_INPUT) if stale else FAULT_INVALID_INPUT
            if self.engaged:
                self._enter_safe_stop(start, vehicle)
                outcome = "safe_stop"
            else:
                self.state, self.trajectory, outcome = STATE_STANDBY, None, "idle"
            self._publish(inputs_valid=False, reused=False)
            return self._record(start, stages, outcome=outcome)

        t, times = clock.now(), self.thread_times()
        snapshot = self._snapshot(start, vehicle)
        feats = self.features(snapshot)
        self._timed(stages, "features", t, times)
        t, times = clock.now(), self.thread_times()
        try:
            proposals = np.asarray(self.planner(feats), dtype=float)
            valid_output = proposals.ndim == 3 and proposals.shape[-1] >= 2 and np.all(np.isfinite(proposals))
        except Exception:  # noqa: BLE001 - a model failure is a status for the loop to act on
            proposals, valid_output = None, False
        self._timed(stages, "inference", t, times)
        # The planning thread's own CPU time in it, on any clock, as a stage of its own (the
        # reports' tables): this against `lap-bench latency` is what sharing the core's caches
        # with other work cost, and against its median whether the machine ran slower.
        stages["inference_cpu"] = self._stage_times["inference"].cpu
        smoothed, status = None, SmoothStatus.INVALID_PLAN
        if valid_output:
            t, times = clock.now(), self.thread_times()
            plan_start = self._plan_start(start, vehicle)
            chosen, chosen_how = self._choose(proposals, snapshot, plan_start, start)
            self._timed(stages, "selection", t, times)
            # The refinements' share of the selection, stage by stage (a miss's record says which
            # stage ran long; a stage the guard stopped before is absent).
            stages.update({f"refine_{name}": cost for name, cost in self._cycle_refine.items()})
            stages.update({f"lite_{name}": cost for name, cost in self._cycle_lite.items()})
            t, times = clock.now(), self.thread_times()
            plan = np.concatenate([np.zeros((1, 2)), chosen], axis=0)
            status, smoothed = self.smoother.smooth(plan, PLAN_DT, plan_start)
            self._timed(stages, "smoothing", t, times)
            if chosen_how == CHOSE_REFINED:  # what the reserve must cover: refinement and smoothing
                self.refine_costs.append(stages["selection"] + stages["smoothing"])
                self.smooth_costs.append(stages["smoothing"])
            else:  # what the pick reserve must cover, and the light refinement's
                self.pick_costs.append(self._pick_s + stages["smoothing"])
                if chosen_how == CHOSE_LITE:
                    self.lite_costs.append(self._lite_s + stages["smoothing"])
                    self.smooth_costs.append(stages["smoothing"])
        else:
            self.model_errors += 1

        elapsed = clock.now() - start
        on_time = elapsed <= self.config.budget_s
        # Why this cycle has no fresh plan ("" = it has one); an overrun counts first.
        if not on_time:
            cause = MISS_OVERRUN
        elif not valid_output:
            cause = MISS_MODEL_ERROR
        elif status is not SmoothStatus.OK:
            cause = f"smoother {status.value}: {self.smoother.last_rejection}"
        else:
            cause = ""
        if not cause:
            self.trajectory = smoothed.shifted(start)
            self.plan_map_xy = _ego_to_map(chosen, snapshot.ego)
            self.state, self.fault, self.miss_streak, outcome = STATE_ACTIVE, FAULT_NONE, 0, "planned"
            reused = False
        else:
            self.miss_streak += 1
            self.fault = (FAULT_MODEL_ERROR if not valid_output else FAULT_DEADLINE_MISSES if not on_time
                          else FAULT_PLAN_REJECTED)
            plan_age = start - self.trajectory.start_time if self.trajectory is not None else math.inf
            if self.state == STATE_SAFE_STOP or self.miss_streak >= self.config.misses_to_safe_stop \
                    or plan_age > self.config.max_plan_age_s:
                self._enter_safe_stop(start, vehicle)
                outcome = "safe_stop"
            else:
                self.state, outcome = STATE_DEGRADED, "reused"
            reused = outcome == "reused"
        t, times = clock.now(), self.thread_times()
        self._publish(inputs_valid=True, reused=reused)
        self._timed(stages, "transmit", t, times)
        record = self._record(start, stages, outcome=outcome, cause=cause)
        self._probe_refinement(start, stages.get("smoothing", 0.0))
        return record

    def _timed(self, stages: dict, name: str, wall_start: float, times_start: ThreadTimes) -> None:
        """Close stage `name`: its wall time [s] into `stages`, the thread's times in it beside."""
        stages[name] = self.clock.now() - wall_start
        self._stage_times[name] = self.thread_times().since(times_start)

    def _record(self, start: float, stages: dict, outcome: str, cause: str = "") -> CycleRecord:
        end = self.clock.now()
        age = stages.get("input_age", float("nan"))
        times = self.thread_times().since(self._cycle_times)
        record = CycleRecord(index=self.index, start=start, stages=stages, total=end - start,
                             missed=bool(cause), end_to_end_age=age + (end - start), outcome=outcome,
                             cause=cause, cpu=times.cpu, queued=times.queued, slices=times.slices,
                             steal=self.steal_clock() - self._cycle_steal, stage_times=self._stage_times)
        self.watchdog.record(record)
        self.index += 1
        return record


def _ego_to_map(xy: np.ndarray, ego: EgoState) -> np.ndarray:
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    return np.stack([ego.x + c * xy[:, 0] - s * xy[:, 1], ego.y + s * xy[:, 0] + c * xy[:, 1]], 1)
