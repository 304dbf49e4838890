"""Named scenario sets: a set's scenario does not depend on the state of the cache."""
import numpy as np

from firmware_sim.world import planners
from firmware_sim.world.generator import generate
from firmware_sim.world.sets import scenario_for, set_specs
from firmware_sim.world.sim import run_scenario


def test_a_set_scenario_scores_the_same_from_a_cold_cache_a_warm_cache_and_no_cache(tmp_path):
    # val60's right_turn-1000004: its expert score moved in the 5th digit between a freshly
    # generated scenario (first run of a checkout) and the cached file (every later run)
    spec = ("right_turn", 1_000_004, 15.0)
    assert spec in set_specs("val60")
    raw = generate(*spec[:2], duration=spec[2])
    cold = scenario_for(spec, tmp_path)  # generates and writes the cache
    warm = scenario_for(spec, tmp_path)  # reads it back
    uncached = scenario_for(spec, None)
    assert raw.ego.x != round(raw.ego.x, 3) or raw.ego.heading != round(raw.ego.heading, 4), \
        "the generator no longer produces unrounded values: this test no longer tells cold from warm"
    assert cold.ego.x == warm.ego.x == uncached.ego.x == round(raw.ego.x, 3)
    scores = [run_scenario(s, planners.make("expert")).score for s in (cold, warm, uncached)]
    for key in scores[0]:
        if isinstance(scores[0][key], float):
            assert scores[0][key] == scores[1][key] == scores[2][key], key
    assert np.isfinite(scores[0]["score"])
