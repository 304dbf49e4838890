"""TorchScript export: eager/script parity, metadata, version check, torch-only loading."""
import json
import subprocess
import sys
import warnings
from typing import Dict, Optional

import numpy as np
import pytest
import torch

from lap_vehicle.features import FEATURE_SHAPES, FEATURE_SPEC_VERSION
from lap_vehicle.features import occupied_slots
from lap_vehicle.planner_artifact import ArtifactError, load_planner, read_metadata
from model.dpm_solver import DPMSolver
from model.export import METADATA_FILE, LAPSampler, WaypointSampler, build_metadata, noise_shape, save_artifact, script
from model_test_utils import batch_of, inputs_of, scenes


@pytest.fixture(scope="module")
def modules(tiny_models):
    vae, teacher, lap = tiny_models
    return {
        "lap_o1s2": LAPSampler(lap, vae, DPMSolver(2, 1), 3),
        "lap_o2s2_cfg": LAPSampler(lap, vae, DPMSolver(2, 2), 2, cfg_scale=2.0),
        "dp": WaypointSampler(teacher, DPMSolver(10, 2, multistep=True), 2),
    }


@pytest.fixture(scope="module")
def artifacts(modules, tmp_path_factory, tiny_cfg):
    from model.configs import config_to_dict

    d = tmp_path_factory.mktemp("art")
    out = {}
    for name in ("lap_o1s2", "dp"):
        m = modules[name]
        meta = build_metadata(name, m, config_to_dict(tiny_cfg), "sha256:test", {"loss": 1.0}, {})
        out[name] = save_artifact(m, d / f"{name}.pt", meta)
    return out


def test_eager_vs_torchscript_parity_on_20_scenes(modules):
    samples = scenes(20, seed=7)  # occupancy sweeps 0 ... 40 agents, 0 ... 6 static objects
    for name, m in modules.items():
        sm = script(m)
        for i in range(0, 20, 5):  # batches of 5 scenes, each a different mix
            f = inputs_of(batch_of(samples[i : i + 5]))
            torch.manual_seed(i)
            n = torch.randn(noise_shape(m, 5))
            with torch.no_grad():
                a, b = m(f, n)["trajectories"], sm(f, n)["trajectories"]
            assert float((a - b).abs().max()) <= 1e-4, name
        f1 = inputs_of(batch_of(samples[:1]))  # batch 1 and internal noise work too
        assert sm(f1)["trajectories"].shape[0] == 1


@pytest.mark.parametrize("kind", ["lap", "dp"])
def test_given_noise_is_scaled_like_the_internal_draw(tiny_models, kind):
    """A given `noise` is a standard normal draw: with the same seed, passing it gives the plan the
    module makes from its own draw, whatever its temperature / noise scale. (Closed-loop
    evaluation passes its seeded noise; the vehicle lets the module draw. Before, a given draw
    skipped the scale, so the baseline was evaluated at noise 1.0 but drove at 0.5.)"""
    vae, teacher, lap = tiny_models
    if kind == "lap":
        m = LAPSampler(lap, vae, DPMSolver(2, 1), 2, temperature=0.5)
    else:
        m = WaypointSampler(teacher, DPMSolver(3, 2, multistep=True), 2, noise_scale=0.5)
    f = inputs_of(batch_of(scenes(2, seed=3)))
    with torch.no_grad():
        torch.manual_seed(11)
        own = m(f)["trajectories"]
        torch.manual_seed(11)
        given = m(f, torch.randn(noise_shape(m, 2)))["trajectories"]
    torch.testing.assert_close(given, own, atol=1e-5, rtol=0)


def test_artifact_metadata(artifacts):
    meta = read_metadata(artifacts["lap_o1s2"])
    assert meta["feature_spec_version"] == FEATURE_SPEC_VERSION
    assert meta["sampler"]["steps"] == 2 and meta["sampler"]["order"] == 1 and meta["num_proposals"] == 3
    assert {k: v["shape"][1:] for k, v in meta["inputs"].items()} == {k: list(s) for k, (s, _) in FEATURE_SHAPES.items()}
    assert meta["outputs"]["trajectories"]["shape"] == ["B", 3, 11, 80, 4]
    assert meta["data_fingerprint"] == "sha256:test" and meta["validation"] == {"loss": 1.0}
    assert meta["config"]["lap"]["latent_dim"] == 10
    art = load_planner(artifacts["dp"])
    assert art.metadata["sampler"]["solver"] == "dpm-solver++(2M)"
    out = art.plan({k: v for k, v in scenes(1)[0].items()})
    assert out["trajectories"].shape == (2, 11, 80, 4)


def _max_diff(a: dict, b: dict) -> float:
    return max(float(np.abs(a[k].astype(np.float64) - b[k]).max()) for k in a if a[k].dtype != bool)


def _cut_and_full(path):
    cut, full = load_planner(path), load_planner(path, cut_padding=False)
    assert cut.cuts_padding and cut.padding_check["max_abs_diff_m"] <= 1e-4, cut.padding_check
    assert not full.cuts_padding and full.padding_check["why"] == "turned off"
    return cut, full


@pytest.mark.parametrize("name", ["lap_o1s2", "dp"])
def test_cutting_trailing_padding_changes_no_output_on_20_scenes(artifacts, name):
    cut, full = _cut_and_full(artifacts[name])
    spec = cut.metadata["noise"]["shape"]
    for i, scene in enumerate(scenes(20, seed=11)):  # 0 ... 40 agents, 0 ... 6 static objects
        noise = torch.randn([1, *spec[1:]], generator=torch.Generator().manual_seed(i))
        a, b = cut.plan(scene, noise), full.plan(scene, noise)
        assert a.keys() == b.keys() and all(a[k].shape == b[k].shape for k in a)
        assert _max_diff(a, b) <= 1e-4, (i, occupied_slots(scene))
        np.testing.assert_array_equal(a["agent_mask"], b["agent_mask"])


@pytest.mark.parametrize("name", ["lap", "dp"])
def test_the_shipped_artifacts_cut_padding_within_float_rounding(name):
    # the trained networks on scenes of the world simulator (lap-bench latency's smoke snapshots),
    # where the groups are cut hard (11 of 32 neighbours, 39 of 70 lanes on validation). Float32
    # sums over fewer slots round differently: on positions tens of metres out that moves the
    # baseline's 10-step plans by up to about 1e-4 m, so the bound is a few times that.
    from lap_bench.latency import scene_features
    from model.closed_loop import ARTIFACT_DIR

    cut, full = _cut_and_full(ARTIFACT_DIR / f"{name}.pt")
    spec = cut.metadata["noise"]["shape"]
    trimmed = 0
    for i, scene in enumerate(scene_features(10)[0]):
        keep = occupied_slots(scene)
        trimmed += keep["neighbors"] < 32 and keep["route_lanes"] < 25
        noise = torch.randn([1, *spec[1:]], generator=torch.Generator().manual_seed(i))
        assert _max_diff(cut.plan(scene, noise), full.plan(scene, noise)) <= 5e-4, (i, keep)
    assert trimmed == 10


def test_an_artifact_that_depends_on_the_slot_count_runs_at_full_shapes(artifacts, tmp_path):
    class SlotCounting(torch.nn.Module):  # adds 1 cm per lane slot: a network that reads the count
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, inputs: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
            out = self.inner(inputs, noise)
            out["trajectories"] = out["trajectories"] + 0.01 * inputs["lanes"].shape[1]
            return out

    class FixedShapes(torch.nn.Module):  # refuses any other shape, as a module traced at them may
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, inputs: Dict[str, torch.Tensor], noise: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
            if inputs["lanes"].shape[1] != 70:
                raise RuntimeError("expected 70 lanes")
            return self.inner(inputs, noise)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        files = {METADATA_FILE: ""}
        inner = torch.jit.load(str(artifacts["lap_o1s2"]), _extra_files=files)
        paths = {}
        for wrapper in (SlotCounting, FixedShapes):
            paths[wrapper.__name__] = tmp_path / f"{wrapper.__name__}.pt"
            torch.jit.save(torch.jit.script(wrapper(inner)), str(paths[wrapper.__name__]), _extra_files=files)
    counting = load_planner(paths["SlotCounting"])
    assert not counting.cuts_padding and "slot count" in counting.padding_check["why"]
    assert counting.padding_check["max_abs_diff_m"] == pytest.approx(0.01 * (70 - 6), abs=1e-4)  # check scene: 6 lanes
    scene = scenes(1)[0]
    noise = torch.randn([1, *counting.metadata["noise"]["shape"][1:]], generator=torch.Generator().manual_seed(0))
    full = load_planner(paths["SlotCounting"], cut_padding=False)
    assert _max_diff(counting.plan(scene, noise), full.plan(scene, noise)) == 0.0  # it plans at full shapes
    fixed = load_planner(paths["FixedShapes"])
    assert not fixed.cuts_padding and "expected 70 lanes" in fixed.padding_check["why"]
    assert fixed.plan(scene)["trajectories"].shape == (3, 11, 80, 4)  # and plans at full shapes


def test_mismatched_feature_version_is_rejected(artifacts, tmp_path):
    with pytest.raises(ArtifactError, match="feature spec"):
        load_planner(artifacts["lap_o1s2"], expected_feature_version="lap-features-0")
    # an artifact whose metadata says another version, loaded by this runtime
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        files = {METADATA_FILE: ""}
        m = torch.jit.load(str(artifacts["lap_o1s2"]), _extra_files=files)
        meta = json.loads(files[METADATA_FILE])
        meta["feature_spec_version"] = "lap-features-999"
        bad = tmp_path / "bad.pt"
        torch.jit.save(m, str(bad), _extra_files={METADATA_FILE: json.dumps(meta)})
    with pytest.raises(ArtifactError, match="lap-features-999"):
        load_planner(bad)
    with pytest.raises(ArtifactError, match="no such"):
        load_planner(tmp_path / "missing.pt")


def test_a_torch_without_torchscript_is_named(artifacts, monkeypatch):
    # torch 2.16 removed torch.jit.load: the loader says so and what to install, not AttributeError
    monkeypatch.delattr(torch.jit, "load")
    with pytest.raises(ArtifactError, match=r"torch<2\.16"):
        load_planner(artifacts["lap_o1s2"])


def test_loads_with_only_torch(artifacts):
    code = (
        "import sys, torch\n"
        f"m = torch.jit.load({str(artifacts['lap_o1s2'])!r})\n"
        "shapes = " + repr({k: (s, d) for k, (s, d) in FEATURE_SHAPES.items()}) + "\n"
        "f = {k: (torch.zeros(1, *s, dtype=torch.bool) if d == 'bool' else torch.zeros(1, *s)) for k, (s, d) in shapes.items()}\n"
        "out = m(f)\n"
        "assert out['trajectories'].shape == (1, 3, 11, 80, 4)\n"
        "assert not [n for n in sys.modules if n.split('.')[0] in ('model', 'lap_vehicle')]\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}, cwd="/")
    assert r.returncode == 0, r.stderr


def test_loader_imports_no_model_code():
    code = "import sys, lap_vehicle.planner_artifact\nassert not [n for n in sys.modules if n.split('.')[0] == 'model'], 'model imported'"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_loader_hides_only_the_torchscript_deprecation(artifacts):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        load_planner(artifacts["lap_o1s2"])
    assert not [x for x in w if "torch.jit" in str(x.message)]
    with warnings.catch_warnings(record=True) as w:  # and the filter does not outlive the call
        warnings.simplefilter("always")
        with warnings.catch_warnings():
            pass
        torch.jit.load(str(artifacts["lap_o1s2"]))
    assert [x for x in w if issubclass(x.category, FutureWarning)]


def test_ego_only_decoding_is_slot_0_of_the_full_decode(tiny_models, tmp_path, tiny_cfg):
    from model.configs import config_to_dict

    vae, _, lap = tiny_models
    full, ego = LAPSampler(lap, vae, DPMSolver(1, 1), 3), LAPSampler(lap, vae, DPMSolver(1, 1), 3, decode_agents=1)
    f = inputs_of(batch_of(scenes(4, seed=3)))
    n = torch.randn(noise_shape(full, 4))
    with torch.no_grad():
        a, b = full(f, n), script(ego)(f, n)
    assert b["trajectories"].shape == (4, 3, 1, 80, 4)
    assert float((a["trajectories"][:, :, :1] - b["trajectories"]).abs().max()) <= 1e-5
    assert torch.equal(a["latents"], b["latents"])  # all agents are still denoised jointly
    meta = build_metadata("lap", ego, config_to_dict(tiny_cfg), "sha256:test", {}, {})
    assert meta["outputs"]["trajectories"]["shape"] == ["B", 3, 1, 80, 4]


def test_export_from_artifact_needs_no_checkpoint(artifacts, tmp_path):
    """`lap-model export --from-artifact`: the weights come across bit for bit, a LAP variant gets
    its own sampler and K, the metadata keeps the validation figures and names its source."""
    from model.cli import main

    assert main(["export", "--from-artifact", str(artifacts["dp"]), "--artifacts", str(tmp_path)]) == 0
    assert main(["export", "--from-artifact", str(artifacts["lap_o1s2"]), "--lap-order", "2", "--lap-steps", "3",
                 "--proposals", "4", "--lap-temperature", "0.5", "--lap-name", "lap-o2s3", "--artifacts", str(tmp_path)]) == 0
    dp_old, dp_new = load_planner(artifacts["dp"]), load_planner(tmp_path / "dp.pt")
    for key, value in dp_old.module.state_dict().items():
        assert torch.equal(value, dp_new.module.state_dict()[key]), key
    scene = {k: v for k, v in scenes(1, seed=5)[0].items() if k in FEATURE_SHAPES}
    noise = torch.randn([1, *dp_new.metadata["noise"]["shape"][1:]])
    torch.testing.assert_close(dp_new.plan(scene, noise)["trajectories"], dp_old.plan(scene, noise)["trajectories"],
                               atol=1e-5, rtol=0)
    variant = load_planner(tmp_path / "lap-o2s3.pt")
    assert (variant.metadata["sampler"]["order"], variant.metadata["sampler"]["steps"]) == (2, 3)
    assert variant.num_proposals == 4 and variant.plan(scene)["trajectories"].shape[0] == 4
    assert variant.metadata["validation"] == {"loss": 1.0}
    assert variant.metadata["derived_from"]["file"] == "lap_o1s2.pt"
    assert variant.module.temperature == 0.5 and variant.metadata["config"]["lap"]["temperature"] == 0.5
    # classifier-free guidance: omega = 1 is the conditional branch alone; another omega moves the plans
    base = load_planner(artifacts["lap_o1s2"])
    assert base.module.cfg_scale == 1.0
    assert main(["export", "--from-artifact", str(artifacts["lap_o1s2"]), "--lap-cfg-scale", "3",
                 "--lap-name", "lap-cfg3", "--artifacts", str(tmp_path)]) == 0
    guided = load_planner(tmp_path / "lap-cfg3.pt")
    assert guided.module.cfg_scale == 3.0 and guided.metadata["config"]["lap"]["cfg_scale"] == 3.0
    lap_noise = torch.randn([1, *base.metadata["noise"]["shape"][1:]])
    assert not np.allclose(guided.plan(scene, lap_noise)["trajectories"], base.plan(scene, lap_noise)["trajectories"])
    with pytest.raises(SystemExit):
        main(["export", "--from-artifact", str(artifacts["dp"]), "--lap-cfg-scale", "2", "--artifacts", str(tmp_path)])


def test_export_from_artifact_sets_the_baselines_noise_scale(artifacts, tmp_path):
    """`--dp-noise-scale` re-scripts the baseline at another initial noise scale (the counterpart of
    LAP's temperature, for a comparison at matched scales): same weights, the scale in the module
    and its config, the same given draw scaled by the new factor; LAP refuses it."""
    from model.cli import main

    assert main(["export", "--from-artifact", str(artifacts["dp"]), "--dp-noise-scale", "1.0", "--dp-name", "dp-n1",
                 "--artifacts", str(tmp_path)]) == 0
    old, new = load_planner(artifacts["dp"]), load_planner(tmp_path / "dp-n1.pt")
    assert old.module.noise_scale == 0.5
    assert new.module.noise_scale == 1.0 and new.metadata["config"]["teacher"]["noise_scale"] == 1.0
    for key, value in old.module.state_dict().items():
        assert torch.equal(value, new.module.state_dict()[key]), key
    scene = {k: v for k, v in scenes(1, seed=5)[0].items() if k in FEATURE_SHAPES}
    noise = torch.randn([1, *new.metadata["noise"]["shape"][1:]])
    # the module scales a given draw by its own factor: old at 2x the draw is new at the draw
    torch.testing.assert_close(new.plan(scene, noise)["trajectories"], old.plan(scene, 2.0 * noise)["trajectories"],
                               atol=1e-4, rtol=0)
    assert not np.allclose(new.plan(scene, noise)["trajectories"], old.plan(scene, noise)["trajectories"])
    with pytest.raises(SystemExit, match="dp-noise-scale"):
        main(["export", "--from-artifact", str(artifacts["lap_o1s2"]), "--dp-noise-scale", "1.0",
              "--artifacts", str(tmp_path)])
