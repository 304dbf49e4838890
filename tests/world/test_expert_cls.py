"""The expert reaches CLS >= 0.90 with no at-fault collision on the fixed 50-scenario set."""
import os

import pytest

from firmware_sim.world.evaluate import evaluate, table


@pytest.mark.slow
def test_expert_cls_on_ci50(tmp_path):
    rep = evaluate("ci50", "expert", reactive=False, jobs=min(2, os.cpu_count() or 1), cache=tmp_path)
    print(table(rep))
    assert rep["num_scenarios"] == 50
    assert rep["cls"] >= 0.90
    assert rep["at_fault_collision_rate"] == 0.0
