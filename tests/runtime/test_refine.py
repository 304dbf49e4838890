"""Refinement of the model's proposals (the paper's "w/ refine."): on the road, in time, and safe."""
import numpy as np

from lap_vehicle.features.snapshot import AgentHistory, LanePolyline, StaticObject
from lap_vehicle.runtime import refine as R
from lap_vehicle.runtime.selection import DT, EGO_WIDTH, DrivableIndex

T = DT * np.arange(1, 81)


def _lane(lane_id=1, y=0.0, half=1.75, speed_limit=None):
    x = np.linspace(-20, 400, 43)
    return LanePolyline(lane_id, np.stack([x, 0 * x + y], 1), np.stack([x, 0 * x + y + half], 1),
                        np.stack([x, 0 * x + y - half], 1), speed_limit=speed_limit)


def _stopped_car(x, y=0.0):
    return AgentHistory(id=1, kind=0, length=4.5, width=1.9, xy=np.tile([x, y], (21, 1)),
                        heading=np.zeros(21), velocity=np.zeros((21, 2)), valid=np.ones(21, bool))


def _with_heading(xy):
    """[T, 4] (x, y, cos, sin) as the artifacts return them, heading along the path."""
    d = np.diff(np.concatenate([[[0.0, 0.0]], xy]), axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([xy, np.cos(h)[:, None], np.sin(h)[:, None]], 1)


def _corner_outside(choice, drivable):
    corners = R.box_corners(choice.candidates[choice.index], choice.headings[choice.index])
    return drivable.lateral_outside(corners.reshape(-1, 2))[0].max()


def test_lateral_outside_follows_a_narrowing_lane_and_each_side():
    x = np.linspace(0, 100, 21)
    left = np.stack([x, 1.75 - 0.01 * x], 1)  # narrows from 1.75 m to 0.75 m on the left
    lane = LanePolyline(1, np.stack([x, 0 * x], 1), left, np.stack([x, 0 * x - 1.75], 1))
    index = DrivableIndex([lane])
    out, normal, limit = index.lateral_outside(np.array([[0.0, 1.5], [100.0, 1.5], [100.0, -1.5]]))
    np.testing.assert_allclose(out, [-0.25, 0.75, -0.25], atol=0.05)
    np.testing.assert_allclose(normal, [[0, 1]] * 3, atol=1e-6)  # the lane's left
    assert np.all(np.isinf(limit))  # no limit on the map


def test_a_path_drifting_off_the_road_is_moved_back_and_a_lane_change_is_not():
    index = DrivableIndex([_lane(1, 0.0), _lane(2, 3.5)])
    drift = np.stack([10 * T, -0.05 * T ** 2], -1)  # out to the right: -3.2 m at 8 s
    change = np.stack([10 * T, 3.5 * np.clip(T / 4, 0, 1)], -1)  # into the left lane
    moved = R.keep_on_road(np.stack([drift, change]), index, (0.0, 0.0), 0.0)
    box_right_edge = moved[0, :, 1] - EGO_WIDTH / 2
    assert drift[-1, 1] - EGO_WIDTH / 2 < -1.75 - 2.0 and box_right_edge.min() > -1.75  # back inside
    np.testing.assert_allclose(moved[0, :5], drift[:5], atol=0.05)  # ramped in, not a jump
    np.testing.assert_allclose(moved[1], change, atol=1e-9)


def test_follow_starts_from_the_current_state_within_jerk_and_accel():
    target = np.full(80, 20.0)  # the model asks for 20 m/s at once
    speed = R.follow(target[None], ego_speed=10.0, ego_accel=0.0)[0]
    accel = np.diff(np.concatenate([[10.0], speed])) / DT
    jerk = np.diff(np.concatenate([[0.0], accel])) / DT
    assert accel.max() <= R.FOLLOW_ACCEL[1] + 1e-9 and np.abs(jerk).max() <= R.FOLLOW_JERK + 1e-9
    assert abs(speed[-1] - 20.0) < 0.5  # and it gets there
    stop = R.follow(np.zeros((1, 80)), ego_speed=5.0, ego_accel=0.0)[0]
    assert stop.min() >= 0.0 and stop[-1] == 0.0


def test_when_every_proposal_runs_into_a_stopped_car_the_refined_plan_brakes():
    index = DrivableIndex([_lane()])
    car = [_stopped_car(35.0)]
    cruise = np.stack([_with_heading(np.stack([10 * T, 0 * T], -1))] * 3)
    choice = R.refine(cruise, car, index, (0.0, 0.0), 0.0, ego_speed=10.0)
    assert choice.scores[choice.index] > 0.0  # a candidate that is clear exists
    assert choice.speed[choice.index].startswith("brake")
    assert choice.candidates[choice.index][-1, 0] < 35.0 - 4.5  # it stands behind the car


def test_corners_off_the_road_veto_a_candidate_whose_centre_stays_in_the_lane():
    index = DrivableIndex([_lane()])
    # centre 1.2 m right of the centreline: inside the 3.5 m lane, but the box sticks out 0.4 m
    hugging = _with_heading(np.stack([10 * T, -1.2 * np.clip(T / 2, 0, 1)], -1))
    choice = R.refine(hugging[None], [], index, (0.0, 0.0), 0.0, ego_speed=10.0)
    assert choice.kept_on_road[choice.index]
    assert _corner_outside(choice, index) <= 0.0


def test_speeding_proposals_are_capped_at_the_limit():
    index = DrivableIndex([_lane(speed_limit=10.0)])
    fast = _with_heading(np.stack([15 * T, 0 * T], -1))
    choice = R.refine(fast[None], [], index, (0.0, 0.0), 0.0, ego_speed=10.0)
    assert choice.speed[choice.index] == "limit"
    chosen = choice.candidates[choice.index]
    speed = np.linalg.norm(np.diff(np.concatenate([[[0.0, 0.0]], chosen]), axis=0), axis=1) / DT
    assert speed.max() <= 10.0 + 1e-6


def test_a_standing_plan_keeps_the_models_heading():
    # A stopped car whose plan jitters by millimetres: headings from position differences
    # would point anywhere, and the tracker turns every pose to the rear axle along its heading.
    rng = np.random.default_rng(0)
    xy = rng.normal(0.0, 0.002, (80, 2))
    heading = np.full(80, 0.01)  # [rad] the model's: straight on
    plan = np.concatenate([xy, np.cos(heading)[:, None], np.sin(heading)[:, None]], 1)
    choice = R.refine(plan[None], [], None, (0.0, 0.0), 0.0, ego_speed=0.0)
    assert np.abs(choice.trajectory[:, 2]).max() <= 0.01 + 1e-9


def test_last_cycles_speed_profile_wins_a_near_tie():
    index = DrivableIndex([_lane()])
    plan = _with_heading(np.stack([10 * T, 0 * T], -1))[None]
    first = R.refine(plan, [], index, (0.0, 0.0), 0.0, ego_speed=10.0)
    assert first.speed[first.index] == "model"
    # a cycle later, last cycle's choice was gentle braking: a small bonus, not a veto
    braking = R.RefinedChoice(0, first.candidates[:1], first.headings[:1], first.proposal[:1],
                              first.kept_on_road[:1], ("brake1.5",), first.scores[:1])
    again = R.refine(plan, [], index, (0.0, 0.0), 0.0, ego_speed=10.0, previous=braking)
    scores = dict(zip(again.speed, again.scores))
    assert again.speed[again.index] == "model"  # braking for nothing still loses on progress
    assert scores["brake1.5"] > R.refine(plan, [], index, (0.0, 0.0), 0.0, ego_speed=10.0).scores[
        list(first.speed).index("brake1.5")]


def test_non_finite_proposals_are_never_chosen():
    index = DrivableIndex([_lane()])
    good = _with_heading(np.stack([10 * T, 0 * T], -1))
    bad = good.copy()
    bad[10, 0] = np.nan
    choice = R.refine(np.stack([bad, good]), [], index, (0.0, 0.0), 0.0, ego_speed=10.0)
    assert choice.proposal[choice.index] == 1
    assert np.all(np.isfinite(choice.candidates[choice.index]))


def test_the_drivable_area_is_the_union_of_lane_polygons_and_areas():
    # Two lanes whose polygons leave a 1 m gap between them (as a lane drop's taper can), and a
    # junction box beyond their ends.
    x = np.linspace(0, 100, 21)
    lower = LanePolyline(1, np.stack([x, 0 * x], 1), np.stack([x, 0 * x + 1.75], 1), np.stack([x, 0 * x - 1.75], 1))
    upper = LanePolyline(2, np.stack([x, 0 * x + 4.5], 1), np.stack([x, 0 * x + 6.25], 1), np.stack([x, 0 * x + 2.75], 1))
    junction = np.array([[100.0, -1.75], [110.0, -1.75], [110.0, 6.25], [100.0, 6.25]])
    index = DrivableIndex([lower, upper], [junction])
    in_wedge = np.array([[50.0, 2.25]])
    assert abs(index.area_outside(in_wedge)[0] - 0.5) < 0.1  # 0.5 m from either polygon
    assert index.area_outside(np.array([[50.0, 0.0], [105.0, 2.0]])).max() == 0.0  # lane, junction
    assert abs(index.area_outside(np.array([[50.0, -3.75]]))[0] - 2.0) < 0.1
    assert index.area_outside(np.array([[5000.0, 0.0]]))[0] == DrivableIndex.RASTER_MARGIN  # off the map


def test_a_static_object_in_the_lane_is_an_obstacle():
    index = DrivableIndex([_lane()])
    cone = StaticObject(x=30.0, y=0.0, heading=0.0, length=0.5, width=0.5)
    cruise = _with_heading(np.stack([10 * T, 0 * T], -1))[None]
    free = R.refine(cruise, [], index, (0.0, 0.0), 0.0, ego_speed=10.0)
    blocked = R.refine(cruise, [], index, (0.0, 0.0), 0.0, ego_speed=10.0, static_objects=[cone])
    assert free.speed[free.index] == "model"
    assert blocked.speed[blocked.index].startswith("brake") and blocked.candidates[blocked.index][-1, 0] < 30.0


def test_a_car_parked_beside_the_lane_does_not_block_it():
    # 3.0 m from the lane's centre to the parked car's: 0.15 m between the two boxes. As a disc
    # (0.8 of its half diagonal) the 4.5 m car would reach 1.9 m into the lane and stop the ego.
    index = DrivableIndex([_lane()])
    parked = StaticObject(x=30.0, y=3.0, heading=0.0, length=4.5, width=1.85)
    cruise = _with_heading(np.stack([10 * T, 0 * T], -1))[None]
    choice = R.refine(cruise, [], index, (0.0, 0.0), 0.0, ego_speed=10.0, static_objects=[parked])
    assert choice.speed[choice.index] == "model" and choice.scores[choice.index] > 0.9


def test_only_agents_within_reach_are_checked():
    near, far = _stopped_car(30.0), _stopped_car(300.0)
    oncoming = AgentHistory(id=2, kind=0, length=4.5, width=1.9, xy=np.tile([200.0, 0.0], (21, 1)),
                            heading=np.full(21, np.pi), velocity=np.tile([-40.0, 0.0], (21, 1)),
                            valid=np.ones(21, bool))  # 200 m away, but closing at 40 m/s
    kept = R.within_reach([near, far, oncoming], (0.0, 0.0), reach=55.0, horizon_s=4.0)
    assert [a.xy[-1, 0] for a in kept] == [30.0, 200.0]


def test_static_objects_are_filtered_by_reach_before_they_become_agents():
    """`standing(objects, ego_xy, reach)` keeps exactly what `within_reach` keeps of all of them
    as standing agents, each numbered by its place in the map's list (the crowded map's hundred
    parked cars are filtered before any is turned into an agent)."""
    from lap_vehicle.runtime.selection import standing

    rng = np.random.default_rng(7)
    objects = [StaticObject(x=float(x), y=float(y), heading=float(h), length=float(le), width=float(w))
               for x, y, h, le, w in zip(rng.uniform(-120, 120, 60), rng.uniform(-120, 120, 60),
                                         rng.uniform(-np.pi, np.pi, 60), rng.uniform(0.5, 12.0, 60),
                                         rng.uniform(0.5, 3.0, 60))]
    ego = (12.0, -5.0)
    for reach in (0.0, 25.0, 60.0, 500.0):
        want = R.within_reach(standing(objects), ego, reach, horizon_s=4.0)
        got = standing(objects, ego, reach)
        assert [a.id for a in got] == [a.id for a in want]
        assert all(np.array_equal(g.xy, w.xy) and g.length == w.length and g.heading[0] == w.heading[0]
                   for g, w in zip(got, want))
    assert 0 < len(standing(objects, ego, 60.0)) < len(objects)  # the filter does filter
    assert standing([], ego, 60.0) == []


def test_forecasts_over_all_agents_at_once_follow_each_agents_own_motion():
    """The batched forecasts: an invalid agent is left out; a standing or slow one (and any agent
    without `lanes`) moves at its constant velocity, rotated into the ego frame; one that moves
    along a lane follows the lane (a direction of travel), as DrivableIndex.along_lane places it."""
    from lap_vehicle.runtime.selection import forecasts

    def agent(i, xy, velocity, valid=True):
        return AgentHistory(id=i, kind=0, length=4.5, width=1.9, xy=np.array([xy], float),
                            heading=np.array([np.arctan2(velocity[1], velocity[0])]),
                            velocity=np.array([velocity], float), valid=np.array([valid]))

    times = DT * np.arange(1, 41)
    index = DrivableIndex([_arc_lane()])
    ego_xy, ego_heading = (-5.0, 2.0), 0.4
    on_lane = agent(1, (0.0, 0.0), (10.0, 0.0))  # on the curve's start, along it
    slow = agent(2, (3.0, 0.1), (0.5, 0.0))  # under 1 m/s: constant velocity even on the lane
    off_lane = agent(3, (0.0, 30.0), (0.0, -6.0))  # crossing, off every lane
    gone = agent(4, (1.0, 1.0), (5.0, 0.0), valid=False)
    c, s = np.cos(ego_heading), np.sin(ego_heading)

    def ego_frame(points):
        d = np.asarray(points, float) - np.asarray(ego_xy)
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

    for lanes in (None, index):
        predicted = forecasts([on_lane, slow, off_lane, gone], ego_xy, ego_heading, times, lanes)
        assert [a.id for a, _, _, _ in predicted] == [1, 2, 3]
        for a, future, velocity, direction in predicted:
            np.testing.assert_allclose(velocity, ego_frame(a.xy[-1] + a.velocity[-1]) - ego_frame(a.xy[-1]),
                                       atol=1e-12)
            if lanes is not None and a.id == 1:
                assert direction is not None
                np.testing.assert_allclose(future, ego_frame(index.along_lane(a.xy[-1], 0.0, 10.0, times)),
                                           atol=1e-12)
                # along the curve, not straight on: 4 s at 10 m/s on a 60 m radius bends the path
                assert np.linalg.norm(future[-1] - (ego_frame(a.xy[-1]) + 4.0 * velocity)) > 5.0
            else:
                assert direction is None
                np.testing.assert_allclose(future, ego_frame(a.xy[-1]) + times[:, None] * velocity, atol=1e-12)
    assert forecasts([gone], ego_xy, ego_heading, times, index) == []


def _arc_lane(radius=60.0, lane_id=1, half=1.75):
    """A left curve of `radius` [m] from the origin, heading +x."""
    phi = np.linspace(-0.3, 2.0, 200)
    centre = np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], 1)
    normal = np.stack([-np.sin(phi), np.cos(phi)], 1)
    return LanePolyline(lane_id, centre, centre + half * normal, centre - half * normal)


def test_when_every_proposal_leaves_a_curve_the_lane_path_keeps_the_speed():
    # The rig's curvy_road (2026-12-17): the model's paths ran straight off a curve, and without
    # a path of its own the refinement could only brake to a stop on a free road.
    lane = _arc_lane()
    index, route = DrivableIndex([lane]), R.RoutePath([lane], [1])
    straight = np.stack([_with_heading(np.stack([9 * T, 0 * T], -1))] * 3)
    choice = R.refine(straight, [], index, (0.0, 0.0), 0.0, ego_speed=9.0, route=route)
    assert choice.proposal[choice.index] == R.LANE_PROPOSAL and choice.speed[choice.index] == "model"
    assert _corner_outside(choice, index) < 0.0  # inside the lane all along
    without = R.refine(straight, [], index, (0.0, 0.0), 0.0, ego_speed=9.0)
    assert without.speed[without.index].startswith("brake")  # the old way out


def test_the_lane_path_starts_at_the_ego_and_closes_its_offset_smoothly():
    lane = _lane()
    route = R.RoutePath([lane], [1])
    path = route.ahead((0.0, 0.8), 0.0, 10.0, 80)  # 0.8 m left of the centreline
    assert np.hypot(*path[0]) < 2.0 and abs(path[0, 1]) < 0.05  # the first point: one spacing ahead of the ego
    assert abs(path[-1, 1] + 0.8) < 1e-6  # on the centreline (ego frame: 0.8 m to its right)
    assert np.all(np.diff(path[:, 1]) <= 1e-9)  # monotonic, no overshoot
    assert route.ahead((0.0, 5.0), 0.0, 10.0, 80) is None  # off the route
    assert route.ahead((0.0, 0.0), np.pi, 10.0, 80) is None  # facing against it
    assert R.RoutePath([lane], [7]).ahead((0.0, 0.0), 0.0, 10.0, 80) is None  # route not on the map


def test_a_kept_braking_profile_builds_to_its_rate_and_a_new_one_starts_gently():
    # Re-planned every cycle from the current speed, "brake3.5" asked for 0.7 m/s^2 for ever (the
    # rig's stop_behind_traffic): its anchor now carries over while it stays chosen.
    index = DrivableIndex([_lane()])
    cruise = np.stack([_with_heading(np.stack([10 * T, 0 * T], -1))] * 3)
    car = [_stopped_car(45.0)]
    speed, accel, previous, first = 10.0, 0.0, None, []
    for _ in range(15):
        choice = R.refine(cruise, car, index, (0.0, 0.0), 0.0, ego_speed=speed, ego_accel=accel, previous=previous)
        assert choice.speed[choice.index].startswith("brake")
        plan = np.concatenate([[speed], np.linalg.norm(np.diff(np.concatenate([[[0, 0]], choice.candidates[choice.index]]), axis=0), axis=1) / DT])
        accel = (plan[1] - plan[0]) / DT  # the vehicle follows the plan's first step
        speed, previous = plan[1], choice
        first.append(accel)
    name = choice.speed[choice.index]
    assert min(first) <= -0.95 * float(name[5:]) and min(first) >= R.PROFILE_FLOOR[R.SPEEDS.index(name)] - 1e-9
    assert first[0] > -0.8  # the first cycle's brake is as gentle as ever


def test_the_ego_keeps_a_standstill_gap_to_a_queue_that_creeps():
    index = DrivableIndex([_lane()])
    lead = AgentHistory(id=1, kind=0, length=4.5, width=1.9, xy=np.tile([6.9, 0.0], (21, 1)),
                        heading=np.zeros(21), velocity=np.tile([0.3, 0.0], (21, 1)), valid=np.ones(21, bool))
    creep = np.stack([_with_heading(np.stack([1.0 * T, 0 * T], -1))] * 3)  # the model creeps on at 1 m/s
    choice = R.refine(creep, [lead], index, (0.0, 0.0), 0.0, ego_speed=0.0)
    ego_front = choice.candidates[choice.index][:40, 0] + R.EGO_LENGTH / 2
    lead_rear = 6.9 + 0.3 * T[:40] - 4.5 / 2
    assert (lead_rear - ego_front).min() >= R.STANDSTILL_GAP - 0.05  # [m] the gap is kept
    far = AgentHistory(id=1, kind=0, length=4.5, width=1.9, xy=np.tile([30.0, 0.0], (21, 1)),
                       heading=np.zeros(21), velocity=np.tile([0.3, 0.0], (21, 1)), valid=np.ones(21, bool))
    free = R.refine(creep, [far], index, (0.0, 0.0), 0.0, ego_speed=0.0)
    assert free.candidates[free.index][39, 0] > 3.0  # with room ahead it moves up


def test_an_agent_on_a_curve_is_forecast_along_its_lane():
    lane = _arc_lane(radius=60.0)
    index = DrivableIndex([lane])
    times = DT * np.arange(1, 41)
    path = index.along_lane(np.array([0.0, 0.3]), 0.0, 12.0, times)  # 0.3 m left of the centre
    radius = np.hypot(path[:, 0], path[:, 1] - 60.0)
    np.testing.assert_allclose(radius, 60.0 - 0.3, atol=0.05)  # on its lane, offset kept
    np.testing.assert_allclose(np.linalg.norm(np.diff(path, axis=0), axis=1), 1.2, atol=0.02)  # at its speed
    assert index.along_lane(np.array([0.0, 5.0]), 0.0, 12.0, times) is None  # off every lane
    assert index.along_lane(np.array([0.0, 0.0]), np.pi, 12.0, times) is None  # against the lane


def test_an_oncoming_car_in_its_own_lane_through_a_curve_is_no_collision():
    # The rig's curvy_road: at constant velocity the oncoming car was forecast across the ego's
    # lane, so every candidate through the curve at speed "collided" and the ego braked to a stop.
    ours = _arc_lane(radius=60.0, lane_id=1)
    phi = np.linspace(2.0, -0.3, 200)  # the lane beside ours, the other way
    centre = np.stack([56.5 * np.sin(phi), 60.0 - 56.5 * np.cos(phi)], 1)
    theirs = LanePolyline(2, centre, centre, centre)
    index, route = DrivableIndex([ours, theirs]), R.RoutePath([ours], [1])
    at = 0.6  # [rad] along the curve, 36 m ahead
    pos = np.array([56.5 * np.sin(at), 60.0 - 56.5 * np.cos(at)])
    course = at + np.pi
    oncoming = AgentHistory(id=5, kind=0, length=4.5, width=1.9, xy=np.tile(pos, (21, 1)),
                            heading=np.full(21, course), velocity=np.tile(12.7 * np.array([np.cos(course), np.sin(course)]), (21, 1)),
                            valid=np.ones(21, bool))
    straight = np.stack([_with_heading(np.stack([9 * T, 0 * T], -1))] * 3)
    choice = R.refine(straight, [oncoming], index, (0.0, 0.0), 0.0, ego_speed=9.0, route=route)
    lane_at_speed = (choice.proposal == R.LANE_PROPOSAL) & (np.array(choice.speed) == "model")
    assert choice.scores[lane_at_speed].min() > 0.5  # not vetoed: no forecast collision
    assert choice.proposal[choice.index] == R.LANE_PROPOSAL


def _approach_and_connector(line_x=40.0, half=1.75):
    """Lane 1 up to a stop line at x = line_x, lane 2 (the signalled connector) beyond it."""
    def straight(lane_id, x0, x1):
        x = np.linspace(x0, x1, max(2, int((x1 - x0) / 10) + 1))
        return LanePolyline(lane_id, np.stack([x, 0 * x], 1), np.stack([x, 0 * x + half], 1),
                            np.stack([x, 0 * x - half], 1))
    lanes = [straight(1, -20.0, line_x), straight(2, line_x, 400.0)]
    return lanes, DrivableIndex(lanes), R.RoutePath(lanes, [1, 2])


def test_a_red_on_the_route_puts_a_stop_line_where_its_lane_begins():
    lanes, _, route = _approach_and_connector(40.0)
    (line,) = route.signal_stops({2: R.LIGHT_RED}, (0.0, 0.0), 0.0, 10.0)
    assert abs(line.x - R.STOP_LINE_DEPTH / 2 - 40.0) < 1e-6 and abs(line.y) < 1e-9  # its near face on the line
    assert line.width == 3.5 and line.length == R.STOP_LINE_DEPTH
    assert route.signal_stops({2: R.LIGHT_RED}, (39.0 - R.EGO_LENGTH / 2, 0.0), 0.0, 1.0)  # 1 m short: held
    # front bumper 0.6 m over the line: inside the junction, it clears it
    assert route.signal_stops({2: R.LIGHT_RED}, (40.6 - R.EGO_LENGTH / 2, 0.0), 0.0, 1.0) == []
    assert route.signal_stops({2: 1}, (0.0, 0.0), 0.0, 10.0) == []  # green
    assert route.signal_stops({7: R.LIGHT_RED}, (0.0, 0.0), 0.0, 10.0) == []  # not on the route
    # yellow: held where 10 m/s can stop at 3 m/s^2 with a metre to spare (17.7 m), not closer
    assert len(route.signal_stops({2: R.LIGHT_YELLOW}, (0.0, 0.0), 0.0, 10.0)) == 1
    assert route.signal_stops({2: R.LIGHT_YELLOW}, (30.0 - R.EGO_LENGTH / 2, 0.0), 0.0, 10.0) == []


def test_the_refined_plan_stops_before_a_red_and_drives_through_a_green():
    lanes, index, route = _approach_and_connector(40.0)
    cruise = np.stack([_with_heading(np.stack([10 * T, 0 * T], -1))] * 3)  # the model drives on at 10 m/s
    red = R.refine(cruise, [], index, (0.0, 0.0), 0.0, ego_speed=10.0, route=route, signals={2: R.LIGHT_RED})
    assert red.stop_lines == 1 and red.scores[red.index] > 0.0
    front = red.candidates[red.index][:, 0] + R.EGO_LENGTH / 2
    assert front.max() < 40.0  # never over the line
    green = R.refine(cruise, [], index, (0.0, 0.0), 0.0, ego_speed=10.0, route=route, signals={2: 1})
    assert green.stop_lines == 0 and green.candidates[green.index][-1, 0] > 60.0
    lanes[1].traffic_light = R.LIGHT_RED
    assert R.lane_signals(lanes) == {2: R.LIGHT_RED}


def test_a_profile_with_a_stop_brakes_to_stand_just_short_of_it():
    # 6 m/s, 25 m to the stop: 0.72 m/s^2 would do now, so it cruises until 1 m/s^2 is needed
    speeds = R.follow(np.full((2, 80), 6.0), ego_speed=6.0, ego_accel=0.0, stop_at=np.array([25.0, np.inf]))
    travelled = np.cumsum(speeds, axis=1) * DT
    assert speeds[0, -1] < 0.1 and 24.0 < travelled[0, -1] <= 25.5  # at its stop (its last 5 cm at walking pace)
    accel = np.diff(np.concatenate([[6.0], speeds[0]])) / DT
    assert np.all(accel[:10] == 0.0) and -1.6 < accel.min() < -0.9  # cruises first, then brakes gently
    np.testing.assert_allclose(speeds[1], 6.0)  # no stop: as before
    standing = R.follow(np.full((1, 80), 10.0), ego_speed=0.0, ego_accel=0.0, stop_at=np.array([1.5]))
    assert standing.max() == 0.0  # within STOP_HOLD of its stop a standing vehicle stays


def test_at_a_red_the_plan_stops_close_to_the_line_not_where_a_brake_profile_ends():
    lanes, index, route = _approach_and_connector(30.0)
    cruise = np.stack([_with_heading(np.stack([6 * T, 0 * T], -1))] * 3)  # the model drives on at 6 m/s
    choice = R.refine(cruise, [], index, (0.0, 0.0), 0.0, ego_speed=6.0, route=route, signals={2: R.LIGHT_RED})
    front = choice.candidates[choice.index][:, 0] + R.EGO_LENGTH / 2
    assert 30.0 - R.STOP_MARGIN - 1.0 < front.max() < 30.0, (choice.speed[choice.index], front.max())
    assert choice.speed[choice.index] in ("model", "limit")  # not brake1.5, which stands 16 m short


def test_the_terms_recompose_every_candidates_score():
    """RefinedChoice.terms say why a candidate won (benchmarks/refine_trace.py reads them): with
    a stopped car ahead, the cruising candidates collide and score 0, and every score is the
    metric's weighted sum of its terms."""
    index = DrivableIndex([_lane()])
    cruise = np.stack([_with_heading(np.stack([10 * T, 0 * T], -1))] * 2)
    choice = R.refine(cruise, [_stopped_car(35.0)], index, (0.0, 0.0), 0.0, ego_speed=10.0)
    t = choice.terms
    allowed = ~t["collision"] & ~t["offroad"]
    if (allowed & ~t["too_close"]).any():
        allowed &= ~t["too_close"]
    expected = allowed * (5 * t["progress"] + 5 * ~t["ttc_bad"] + 4 * t["speed_ok"] + 2 * t["comfort"]) / 16
    np.testing.assert_allclose(choice.scores, expected, atol=1e-12)
    model = np.array(choice.speed) == "model"
    assert t["collision"][model].all() and not t["collision"][choice.index]


def _dead_end(end_x=60.0, half=1.75):
    """Lane 1 ends at x = end_x and nothing continues it; lane 2 beside it runs the other way and
    starts level with the end, as the world's two-lane roads end."""
    x = np.linspace(-20.0, end_x, 9)
    ahead = LanePolyline(1, np.stack([x, 0 * x], 1), np.stack([x, 0 * x + half], 1), np.stack([x, 0 * x - half], 1))
    back = LanePolyline(2, np.stack([x[::-1], 0 * x + 2 * half], 1), np.stack([x[::-1], 0 * x + 3 * half], 1),
                        np.stack([x[::-1], 0 * x + half], 1))
    lanes = [ahead, back]
    return lanes, DrivableIndex(lanes), R.RoutePath(lanes, [1])


def test_a_route_that_ends_with_the_road_is_a_dead_end_and_one_that_goes_on_is_not():
    _, _, route = _dead_end(60.0)
    assert route.dead_end
    (line,) = route.signal_stops({}, (0.0, 0.0), 0.0, 5.0)  # no signals: the dead end alone
    assert abs(line.x - (60.0 - R.DEAD_END_DEPTH / 2)) < 1e-6 and line.width == R.DEAD_END_LANES * 3.5
    assert route.signal_stops({}, (-200.0, 0.0), 0.0, 0.0) == []  # not yet in reach
    lanes, _, connected = _approach_and_connector(40.0)
    assert connected.dead_end  # the map's edge, 400 m on, is the road's end too
    assert not R.RoutePath(lanes, [1]).dead_end  # lane 2 starts where lane 1 ends: the road goes on


def test_the_refined_plan_stops_short_of_a_dead_end_and_not_past_it_into_the_lane_beside():
    """The 10 min rig drive: the model's proposals drive on past the road's end (and lane 2 beside
    it starts there, so a path that bends into it stays on drivable ground for a while)."""
    _, index, route = _dead_end(25.0)
    on = np.stack([5 * T, 0 * T], -1)
    bending = np.stack([5 * T, np.clip(5 * T - 15.0, 0.0, 3.5)], -1)  # into lane 2 over the last 10 m
    proposals = np.stack([_with_heading(on), _with_heading(bending), _with_heading(on)])
    choice = R.refine(proposals, [], index, (0.0, 0.0), 0.0, ego_speed=5.0, route=route)
    front = choice.candidates[choice.index][:, 0] + R.EGO_LENGTH / 2
    assert choice.stop_lines == 1 and choice.scores[choice.index] > 0.0
    assert front.max() < 25.0 - R.DEAD_END_DEPTH, (choice.speed[choice.index], front.max())
