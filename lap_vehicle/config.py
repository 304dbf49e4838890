"""Runtime configuration: TOML, with every default in `default_config.toml` beside this file."""
from __future__ import annotations

import tomllib
from pathlib import Path

DEFAULT_CONFIG = Path(__file__).with_name("default_config.toml")


class ConfigError(ValueError):
    pass


def load_config(path: str | Path | None = None) -> dict:
    """Defaults overlaid with `path`; an unknown section or key, or a wrong type, names the field."""
    with open(DEFAULT_CONFIG, "rb") as handle:
        config = tomllib.load(handle)
    if path is None:
        return config
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            user = tomllib.load(handle)
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such config file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    for section, values in user.items():
        if section not in config or not isinstance(values, dict):
            raise ConfigError(f"{path}: unknown section [{section}]; known: {sorted(config)}")
        for key, value in values.items():
            if key not in config[section]:
                raise ConfigError(f"{path}: [{section}] {key}: unknown key; known: {sorted(config[section])}")
            default = config[section][key]
            if isinstance(default, bool) != isinstance(value, bool) or not isinstance(value, type(default)) \
                    and not (isinstance(default, float) and isinstance(value, int)):
                raise ConfigError(f"{path}: [{section}] {key}: expected {type(default).__name__}, got {value!r}")
            config[section][key] = type(default)(value)
    if not config["runtime"]["gil_switch_interval_ms"] > 0:
        raise ConfigError(f"{path}: [runtime] gil_switch_interval_ms: must be > 0 ms, got "
                          f"{config['runtime']['gil_switch_interval_ms']!r}")
    for key in ("setpoint_rt_priority", "planner_rt_priority", "receive_rt_priority"):
        if not 0 <= config["runtime"][key] <= 99:
            raise ConfigError(f"{path}: [runtime] {key}: must be 0 (normal priority) or a SCHED_FIFO "
                              f"priority 1..99, got {config['runtime'][key]!r}")
    if not 0 <= config["runtime"]["receive_batch_ms"] <= 10:
        raise ConfigError(f"{path}: [runtime] receive_batch_ms: must be 0 (a wake-up per frame) or a drain "
                          f"period of at most 10 ms (a third of the shortest input timeout, 30 ms), got "
                          f"{config['runtime']['receive_batch_ms']!r}")
    if config["runtime"]["setpoint_transmit"] not in ("python", "timer"):
        raise ConfigError(f"{path}: [runtime] setpoint_transmit: must be \"python\" or \"timer\", got "
                          f"{config['runtime']['setpoint_transmit']!r}")
    if not config["loop"]["refine_reserve_margin"] >= 1.0:
        raise ConfigError(f"{path}: [loop] refine_reserve_margin: must be >= 1 (a smaller one starts "
                          f"refinements their measured cost says do not fit), got "
                          f"{config['loop']['refine_reserve_margin']!r}")
    cpus = config["runtime"]["planner_cpus"]
    if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in cpus):
        raise ConfigError(f"{path}: [runtime] planner_cpus: expected a list of CPU numbers >= 0 "
                          f"(e.g. [3]), or [] for no pinning, got {cpus!r}")
    return config
