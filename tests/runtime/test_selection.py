"""Proposal selection: collisions and leaving the road are vetoed, progress wins otherwise."""
import numpy as np

from lap_vehicle.features.snapshot import AgentHistory, LanePolyline, StaticObject
from lap_vehicle.runtime.selection import DrivableIndex, select_proposal

T = 0.1 * np.arange(1, 81)


def _lane():
    x = np.linspace(-20, 300, 33)
    return LanePolyline(1, np.stack([x, 0 * x], 1), np.stack([x, 0 * x + 1.75], 1),
                        np.stack([x, 0 * x - 1.75], 1))


def _stopped_car(x):
    return AgentHistory(id=1, kind=0, length=4.5, width=1.9, xy=np.tile([x, 0.0], (21, 1)),
                        heading=np.zeros(21), velocity=np.zeros((21, 2)), valid=np.ones(21, bool))


def test_offroad_proposal_is_vetoed_even_if_it_goes_further():
    straight = np.stack([10 * T, 0 * T], -1)
    veering = np.stack([12 * T, 0.8 * T ** 2], -1)  # leaves the 3.5 m lane within 2 s
    result = select_proposal(np.stack([veering, straight]), [], DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert result.offroad.tolist() == [True, False] and result.index == 1


def test_proposal_into_a_stopped_car_is_vetoed():
    cruise = np.stack([10 * T, 0 * T], -1)
    stop_at = 20.0  # [m] braking to stand 8 m behind the car's centre at 28 m
    braking = np.stack([np.minimum(10 * T - 2.5 * T ** 2, stop_at) * (T < 2) + stop_at * (T >= 2), 0 * T], -1)
    result = select_proposal(np.stack([cruise, braking]), [_stopped_car(28.0)], DrivableIndex([_lane()]),
                             (0.0, 0.0), 0.0)
    assert result.collision.tolist() == [True, False] and result.index == 1


def test_a_static_object_vetoes_the_proposal_that_hits_it():
    """The map's static objects (a cone, a parked car) are obstacles for the pick as their own
    boxes, as for the refinement: without them the pick drove into a parked car it had no
    track of (pass_static_obstacle, smoke 4000007, at-fault collision). A cone beside the lane
    (y = 3 m) stops nothing, and objects far behind are left out of the checks."""
    cruise = np.stack([10 * T, 0 * T], -1)
    stop_at = 20.0  # [m] braking to stand 8 m behind the cone at 28 m
    braking = np.stack([np.minimum(10 * T - 2.5 * T ** 2, stop_at) * (T < 2) + stop_at * (T >= 2), 0 * T], -1)
    cone = StaticObject(x=28.0, y=0.0, heading=0.0, length=1.0, width=1.0)
    beside = StaticObject(x=28.0, y=3.0, heading=0.0, length=1.0, width=1.0)
    behind = StaticObject(x=-200.0, y=0.0, heading=0.0, length=4.5, width=1.9)
    plans = np.stack([cruise, braking])
    unaware = select_proposal(plans, [], DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert unaware.collision.tolist() == [False, False] and unaware.index == 0
    result = select_proposal(plans, [], DrivableIndex([_lane()]), (0.0, 0.0), 0.0, static_objects=[cone, behind])
    assert result.collision.tolist() == [True, False] and result.index == 1
    result = select_proposal(plans, [], DrivableIndex([_lane()]), (0.0, 0.0), 0.0, static_objects=[beside])
    assert result.collision.tolist() == [False, False] and result.index == 0


def test_map_frame_transform_of_the_ego():
    # The ego stands at (100, 50) heading north; its lane runs north. Straight ahead is on the road.
    y = np.linspace(0, 400, 41)
    lane = LanePolyline(2, np.stack([0 * y + 100, y], 1), np.stack([0 * y + 98.25, y], 1),
                        np.stack([0 * y + 101.75, y], 1))
    ahead = np.stack([10 * T, 0 * T], -1)
    sideways = np.stack([0 * T, -10 * T], -1)  # ego-frame right = map east: off the road
    result = select_proposal(np.stack([sideways, ahead]), [], DrivableIndex([lane]), (100.0, 50.0), np.pi / 2)
    assert result.offroad.tolist() == [True, False] and result.index == 1


def test_nan_proposal_scores_zero():
    good = np.stack([10 * T, 0 * T], -1)
    bad = good.copy()
    bad[5, 0] = np.nan
    result = select_proposal(np.stack([bad, good]), [], DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert result.scores[0] == 0 and result.index == 1


def test_when_every_proposal_is_out_the_least_bad_one_is_taken():
    car = [_stopped_car(28.0)]
    fast = np.stack([12 * T, 0 * T], -1)  # hits the car at about 1.8 s
    slow = np.stack([6.5 * T, 0 * T], -1)  # hits it at 3.8 s: more room to brake
    creep = np.stack([5 * T, 0 * T], -1) * (T < 3)[:, None] + np.array([15.0, 0.0]) * (T >= 3)[:, None]
    result = select_proposal(np.stack([fast, slow]), car, DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert result.collision.all() and result.scores.max() == 0 and result.index == 1
    # a proposal that only leaves the road beats any collision; a non-finite one is never taken
    off_road = np.stack([5 * T, 0.8 * T ** 2], -1)
    nan = creep.copy()
    nan[3, 1] = np.nan
    result = select_proposal(np.stack([nan, fast, off_road]), car, DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert result.collision.tolist() == [False, True, False] and result.offroad[2] and result.index == 2
    # with the same first collision (3.8 s), the shorter path
    longer = np.stack([6.5 * T + 2.0 * np.maximum(T - 3.75, 0) ** 2, 0 * T], -1)
    result = select_proposal(np.stack([longer, slow]), car, DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert result.index == 1
    # of two that only leave the road, the one that leaves it least, even if it goes further
    drift = np.stack([10 * T, 0.05 * T ** 2], -1)  # 1.45 m outside at 8 s, 80 m long
    sidestep = np.stack([T, 0 * T + 5.0], -1)  # 3.25 m outside, 13 m long
    result = select_proposal(np.stack([sidestep, drift]), [], DrivableIndex([_lane()]), (0.0, 0.0), 0.0)
    assert result.offroad.all() and result.index == 1


def _reference_checks(xy, seg, heading, predicted, horizon, boxes):
    """agent_checks' collision, first hit [s] and TTC, by plain loops over agents, plans, times
    and the ego's three discs: the definition, without the vectorisation or the pruning."""
    import math

    from lap_vehicle.runtime.selection import DT, EGO_LENGTH, EGO_WIDTH

    k, steps, _ = xy.shape
    ego_radius = math.hypot(EGO_LENGTH / 6, EGO_WIDTH / 2)
    collision, first_hit, ttc_bad = np.zeros(k, bool), np.full(k, np.inf), np.zeros(k, bool)

    def gap(point, centre, agent, axis):
        d = point - centre
        if axis is None:
            return math.hypot(*d) - (ego_radius + 0.5 * math.hypot(agent.length, agent.width) * 0.8)
        u = abs(d @ axis) - agent.length / 2
        v = abs(d @ np.array([-axis[1], axis[0]])) - agent.width / 2
        return math.hypot(max(u, 0.0), max(v, 0.0)) - ego_radius

    for agent, future, velocity, direction in predicted:
        as_box = boxes or direction is not None
        for i in range(k):
            for t in range(horizon):
                axis = None
                if as_box:
                    axis = direction[t] if direction is not None else np.array(
                        [math.cos(agent.heading[-1]), math.sin(agent.heading[-1])])
                forward = np.array([math.cos(heading[i, t]), math.sin(heading[i, t])])
                for offset in (-EGO_LENGTH / 3, 0.0, EGO_LENGTH / 3):
                    if gap(xy[i, t] + offset * forward, future[t], agent, axis) < 0.0:
                        collision[i] = True
                        first_hit[i] = min(first_hit[i], DT * (t + 1))
                ahead = xy[i, t] + 0.95 * seg[i, t] / DT
                if gap(ahead, future[t] + 0.95 * velocity, agent, axis) < 0.0:
                    ttc_bad[i] = True
    return collision, first_hit, ttc_bad


def test_agent_checks_match_their_definition_for_near_and_far_agents():
    """Random scenes with agents anywhere from touching to far: the vectorised checks, which drop
    the agents no plan comes near, give exactly what the plain definition gives."""
    from lap_vehicle.runtime.selection import DT, agent_checks, forecasts, path_segments

    rng = np.random.default_rng(4)
    times = DT * np.arange(1, 41)
    hits = ttcs = 0
    for scene in range(12):
        k = 4
        speed = rng.uniform(0.0, 12.0, (k, 1))
        lateral = rng.uniform(-1.0, 1.0, (k, 1)) * times[None] ** 2 * 0.05
        xy = np.stack([np.cumsum(np.repeat(speed, 40, 1) * DT, axis=1), lateral], -1)
        seg, heading = path_segments(xy)
        agents = []
        for a in range(6):
            start = rng.uniform([-10.0, -8.0], [50.0, 8.0])
            velocity = rng.uniform(-8.0, 8.0, 2) * (a % 3 != 0)  # some stand
            agents.append(AgentHistory(id=a, kind=1, length=rng.uniform(0.5, 6.0), width=rng.uniform(0.5, 2.5),
                                       xy=start[None], heading=np.array([rng.uniform(-np.pi, np.pi)]),
                                       velocity=velocity[None], valid=np.ones(1, bool)))
        predicted = forecasts(agents, (0.0, 0.0), 0.0, times)
        for boxes in (False, True):
            got = agent_checks(xy, seg, heading, [], (0.0, 0.0), 0.0, 4.0, boxes=boxes, predicted=predicted)
            want = _reference_checks(xy, seg, heading, predicted, 40, boxes)
            for g, w in zip(got, want):
                np.testing.assert_array_equal(g, w)
            hits += int(want[0].sum())
            ttcs += int(want[2].sum())
    assert hits > 5 and ttcs > 5  # the scenes do collide: the near agents were checked, not only the far


def test_nothing_after_the_collision_horizon_is_checked():
    """agent_checks judges the first `collision_horizon_s` only: whole 8 s plans give what the
    same plans cut at the horizon give, and a car they reach only after it is no collision."""
    from lap_vehicle.runtime.selection import agent_checks, forecasts, path_segments

    cruise = np.stack([10 * T, 0 * T], -1)[None]  # 8 s at 10 m/s
    late = _stopped_car(60.0)  # reached at about 5.5 s
    early = _stopped_car(30.0)  # reached at about 2.5 s
    for agents in ([late], [early], [late, early]):
        whole = agent_checks(cruise, *path_segments(cruise), agents, (0.0, 0.0), 0.0, 4.0)
        cut = cruise[:, :40]
        want = agent_checks(cut, *path_segments(cut), agents, (0.0, 0.0), 0.0, 4.0)
        given = agent_checks(cruise, *path_segments(cruise), [], (0.0, 0.0), 0.0, 4.0,
                             predicted=forecasts(agents, (0.0, 0.0), 0.0, T))  # forecasts over 8 s
        for w, g, p in zip(want, whole, given):
            np.testing.assert_array_equal(g, w)
            np.testing.assert_array_equal(p, w)
        assert whole[0][0] == any(a is early for a in agents)


def _moving_agent(x, y, vx, length=1.8, width=0.7):
    """A road user at (x, y) now, moving at vx [m/s] along x (a cyclist by default)."""
    history = x - vx * 0.1 * np.arange(20, -1, -1)
    return AgentHistory(id=7, kind=0, length=length, width=width, xy=np.stack([history, np.full(21, y)], 1),
                        heading=np.zeros(21), velocity=np.tile([vx, 0.0], (21, 1)), valid=np.ones(21, bool))


def test_an_agent_closing_from_behind_is_not_the_plans_collision_and_one_ahead_is():
    """As the metric's at-fault rule: a cyclist 22 m behind at 4.8 m/s (the 10 min rig drive's)
    reaches a standing ego in 4 s whatever it plans, so it vetoes no plan; when every standing
    plan "collided" with it, the least bad plan drove away from it, off the end of the road.
    The same cyclist ahead, coming at the ego, still vetoes the standing plan."""
    standing = np.zeros((80, 2))
    creeping = np.stack([0.5 * T, 0 * T], -1)
    lanes = DrivableIndex([_lane()])
    behind = select_proposal(np.stack([creeping, standing]), [_moving_agent(-22.0, 0.9, 4.84)], lanes, (0.0, 0.0), 0.0)
    assert behind.collision.tolist() == [False, False]
    ahead = select_proposal(np.stack([creeping, standing]), [_moving_agent(22.0, 0.0, -4.84)], lanes, (0.0, 0.0), 0.0)
    assert ahead.collision.tolist() == [True, True]
    parked_behind = StaticObject(x=-5.5, y=0.0, heading=0.0, length=4.5, width=1.9)  # backed into: a static one counts
    reversing = np.stack([-0.5 * T, 0 * T], -1)
    result = select_proposal(np.stack([reversing, standing]), [], lanes, (0.0, 0.0), 0.0, static_objects=[parked_behind])
    assert result.collision.tolist() == [True, False]
