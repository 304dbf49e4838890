"""gen-data (sharded, resumable, features or raw) and the pictures."""
import json
import pickle

import numpy as np
import pytest
from PIL import Image

from firmware_sim.world.datagen import gen_data, samples_from_scenario
from firmware_sim.world.generator import generate
from firmware_sim.world.render import render_run_gif, render_scene
from firmware_sim.world.sim import run_scenario
from firmware_sim.world import planners


def test_samples_and_targets_align():
    feats = pytest.importorskip("lap_vehicle.features")
    s = generate("follow_lead", 8, duration=9.0)
    recs = samples_from_scenario(s, every=5, features=True)
    assert len(recs) == 3  # steps 20, 25, 30 have an 8 s future
    r = recs[0]
    assert r["ego_future"].shape == (80, 3) and r["agents_future"].shape == (32, 80, 3)
    assert r["target"].shape == feats.TARGET_SHAPES["target"][0]
    # the ego target in the ego frame starts near the origin, ahead of the car
    assert abs(r["target"][0, 0, 1]) < 0.5 and r["target"][0, -1, 0] > 0
    ids = r[feats.NEIGHBOR_IDS_KEY]
    j = int(np.argmax(ids >= 0))
    fut = r["agents_future"][j]
    a = next(a for a in s.agents if a.id == ids[j])
    assert np.allclose(fut[0, :2], [a.x[21], a.y[21]], atol=1e-3)


def test_gen_data_shards_and_resume(tmp_path):
    out = tmp_path / "d"
    assert gen_data(str(out), 12, workers=2, shard_size=6, duration=9.0, every=5, features="off") == 0
    shards = sorted(out.glob("shard_*.pkl"))
    assert len(shards) == 2
    recs = pickle.load(open(shards[0], "rb"))
    assert len(recs) == 6 and "snapshot" in recs[0]
    m = json.loads((out / "manifest.json").read_text())
    assert m["written_now"] == 12
    before = shards[0].stat().st_mtime_ns
    gen_data(str(out), 12, workers=1, shard_size=6, duration=9.0, every=5, features="off")
    assert shards[0].stat().st_mtime_ns == before  # resumed: nothing rewritten
    assert json.loads((out / "manifest.json").read_text())["written_now"] == 0


def test_render_png_and_gif(tmp_path):
    s = generate("left_turn", 3, duration=1.0)
    res = run_scenario(s, planners.make("expert"), record_plans=True)
    png = render_scene(s, tmp_path / "a.png", plan=res.plans[0])
    im = Image.open(png)
    assert im.size[0] > 300 and len(np.unique(np.asarray(im.convert("RGB")).reshape(-1, 3), axis=0)) > 20
    gif = render_run_gif(s, res, tmp_path / "a.gif", every=3)
    g = Image.open(gif)
    assert g.n_frames >= 3
