"""lap-ecu's Python entry point: spec checks and the argument hand-over to the C binary."""
from __future__ import annotations

import pytest

from firmware_sim.ecu import cli


@pytest.mark.parametrize("spec", ["vcan0", "can0", "socketcan:vcan1", "socketcand://127.0.0.1:29536/vcan0",
                                  "socketcand://localhost:1/can1", "socketcand://[::1]:29536/vcan0"])
def test_good_specs(spec):
    assert cli.check_spec(spec) == spec


@pytest.mark.parametrize("spec", ["", "ftp://x", "socketcand://127.0.0.1/vcan0", "socketcand://127.0.0.1:0/vcan0",
                                  "socketcand://127.0.0.1:70000/vcan0", "socketcand://:5/vcan0",
                                  "a-very-long-interface-name", "vcan0 ; rm", "socketcand://h:1/"])
def test_bad_specs(spec):
    with pytest.raises(ValueError, match="bad --can spec"):
        cli.check_spec(spec)


def test_arguments_are_handed_to_the_binary():
    args = cli.parser().parse_args(["--can", "vcan0", "--x", "1.5", "--speed", "3", "--curvature", "-0.01",
                                    "--fault-drop", "0.25", "--fault-freeze-counter", "--fault-start", "2", "--lockstep"])
    argv = cli.to_argv(args)
    assert argv[:2] == ["--can", "vcan0"]
    pairs = dict(zip(argv[::2], argv[1::2]))
    assert pairs["--x"] == "1.5" and pairs["--speed"] == "3.0" and pairs["--fault-drop"] == "0.25"
    assert pairs["--curvature"] == "-0.01"
    assert "--fault-freeze-counter" in argv and "--lockstep" in argv and "--fault-silent" not in argv


@pytest.mark.parametrize("argv", [["--can", "vcan0", "--fault-drop", "1.5"], ["--can", "vcan0", "--speed", "-1"],
                                  ["--can", "vcan0", "--x", "nan"], ["--can", "vcan0", "--fault-delay-ms", "900"],
                                  ["--can", "nope://"]])
def test_bad_arguments_exit_with_usage(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert "lap-ecu: error:" in capsys.readouterr().err
