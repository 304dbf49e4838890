"""Control children (lock-step, `lap-rig --fast`): commands on stdin, answers from stdout, every
line also in the log; an exit or a silence while the master waits is a ChildGone, not a hang."""
import re
import sys

import pytest

from firmware_sim.rig.supervisor import ChildGone, ProcessGroup

ECHO = ("import sys\n"
        "print('banner', flush=True)\n"
        "print('to stderr', file=sys.stderr, flush=True)\n"
        "for line in sys.stdin:\n"
        "    if line.strip() == 'quit': break\n"
        "    if line.strip() == 'bad': print('error: bad', flush=True); continue\n"
        "    if line.strip() == 'mute': continue\n"
        "    print('noise', flush=True); print('done ' + line.split()[1], flush=True)\n"
        "sys.exit(0)\n")


def test_commands_answers_log_and_exit(tmp_path):
    with ProcessGroup(tmp_path) as group:
        child = group.start("echo", [sys.executable, "-c", ECHO], control=True)
        for t in (0, 20000, 40000):
            child.send(f"tick {t}")
            assert child.expect(re.compile(r"^done (\d+)"), 30).group(1) == str(t)
        child.send("bad")
        with pytest.raises(ChildGone, match="refused"):
            child.expect(re.compile(r"^done"), 30)
        child.send("mute")
        with pytest.raises(ChildGone, match="did not answer"):
            child.expect(re.compile(r"^done"), 0.3)
        child.expected_exit = True
        child.send("quit")
        with pytest.raises(ChildGone, match="exited with code 0"):
            child.expect(re.compile(r"^done"), 30)
        assert child.process.wait(10) == 0 and not group.crashed()
        child.reader.join(5)
        log = (tmp_path / "echo.log").read_text()
        assert "banner" in log and "to stderr" in log and log.count("done ") == 3
        with pytest.raises(ChildGone, match="no longer reads"):
            for _ in range(100):  # the pipe breaks on the first write or two after the exit
                child.send("tick 1")


def test_a_stop_request_aborts_the_wait(tmp_path):
    class Stop(Exception):
        pass

    def alive():
        raise Stop()

    with ProcessGroup(tmp_path) as group:
        child = group.start("echo", [sys.executable, "-c", ECHO], control=True)
        child.send("mute")
        with pytest.raises(Stop):
            child.expect(re.compile(r"^done"), 30, alive)
