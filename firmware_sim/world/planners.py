"""Planner registry: planners by name, imported lazily.

A planner is any callable Observation -> trajectory ([N, 3] map-frame poses at t+0.1 ... s, or a
sim.Plan). Register a factory (a zero-argument callable returning a fresh planner per run):

    from firmware_sim.world.planners import register
    register("lap", "model.closed_loop:make_planner")      # "module:attr", imported on first use

Other packages can also expose planners through the entry-point group ``lap_sim.planners``
(name = "module:factory"), or a user can pass ``--planner module:factory`` directly.
"""
from __future__ import annotations

import importlib
import os
from typing import Callable

_REGISTRY: dict[str, Callable | str] = {}
ENTRY_POINT_GROUP = "lap_sim.planners"


def register(name: str, factory: Callable | str) -> None:
    _REGISTRY[name] = factory


def _load(spec: str) -> Callable:
    mod, _, attr = spec.partition(":")
    if not attr:
        raise ValueError(f"planner spec {spec!r}: expected 'module:factory'")
    obj = importlib.import_module(mod)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def _entry_points() -> dict[str, str]:
    try:
        from importlib.metadata import entry_points

        return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    except Exception:  # metadata of a broken install must not break the built-ins
        return {}


def names() -> list[str]:
    return sorted(set(_REGISTRY) | set(_entry_points()))


def factory(name: str) -> Callable:
    """Zero-argument factory for a planner name, an entry point, or 'module:factory'."""
    f = _REGISTRY.get(name)
    if f is None:
        f = _entry_points().get(name)
    if f is None and ":" in name:
        f = name
    if f is None:
        raise KeyError(f"unknown planner {name!r}; known: {', '.join(names())} (or pass module:factory)")
    if isinstance(f, str):
        f = _load(f)
    return f


# A stochastic planner (the learned ones) seeds its sampler noise from this variable at
# construction (default 0); `lap-sim eval --noise-seed N` sets it around each run.
NOISE_SEED_ENV = "LAP_EVAL_NOISE_SEED"


def noise_seed() -> int:
    return int(os.environ.get(NOISE_SEED_ENV, "0"))


def make(name: str, noise_seed: int | None = None):
    """A fresh planner; `noise_seed` (stochastic planners only) for this construction."""
    if noise_seed is None:
        return factory(name)()
    old = os.environ.get(NOISE_SEED_ENV)
    os.environ[NOISE_SEED_ENV] = str(int(noise_seed))
    try:
        return factory(name)()
    finally:
        if old is None:
            del os.environ[NOISE_SEED_ENV]
        else:
            os.environ[NOISE_SEED_ENV] = old


def _expert():
    from .expert import ExpertPlanner

    return ExpertPlanner()


def _idm():
    from .expert import IDMPlanner

    return IDMPlanner()


def _artifact(name: str):
    def make():
        from model.closed_loop import factory

        return factory(name)()

    return make


register("expert", _expert)
register("idm", _idm)
# The shipped TorchScript artifacts (model/artifacts; LAP_ARTIFACT_DIR overrides the folder),
# each also with the paper's refinement ("-refine": lap_vehicle/runtime/refine.py).
for _name in ("lap", "lap-o1s1", "lap-o1s2", "lap-o1s3", "lap-o2s2", "dp"):
    register(_name, _artifact(_name))
    register(_name + "-refine", _artifact(_name + "-refine"))
    register(_name + "-refine-lite", _artifact(_name + "-refine-lite"))  # the runtime's late cycles
