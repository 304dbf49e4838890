"""World simulator: scenario format, procedural generator, reactive traffic, expert driver,
closed-loop simulation, nuPlan-style scoring, sensors, rendering and data generation."""
from .scenario import Scenario, ScenarioFormatError, load_scenario, save_scenario

__all__ = ["Scenario", "ScenarioFormatError", "load_scenario", "save_scenario"]
