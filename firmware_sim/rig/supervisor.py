"""Start, watch and always clean up the rig's child processes.

Each child runs in its own session (process group), with stdout and stderr in a log file, so the
rig can signal a child together with anything it started, and nothing outlives the rig: on a
normal end, on Ctrl-C, on SIGTERM and when a child crashes, `stop_all()` sends SIGTERM to every
group in reverse start order, waits, then SIGKILLs what is left.
"""
from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Child:
    name: str
    argv: list[str]
    process: subprocess.Popen
    log_path: Path
    critical: bool = True  # a crash of a critical child ends the run
    expected_exit: bool = False  # set when the rig itself stops or kills it


@dataclass
class ChildExit:
    name: str
    returncode: int
    log_tail: str


@dataclass
class ProcessGroup:
    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: list[str], env: dict | None = None, critical: bool = True,
              cwd: str | None = None) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "wb")
        try:
            process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       env={**os.environ, **(env or {})}, cwd=cwd, start_new_session=True)
        finally:
            log.close()  # the child holds its own descriptor
        child = Child(name, argv, process, log_path, critical)
        self.children.append(child)
        return child

    def get(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)

    def crashed(self) -> list[ChildExit]:
        """Children that exited on their own, not asked to."""
        out = []
        for child in self.children:
            code = child.process.poll()
            if code is not None and not child.expected_exit:
                out.append(ChildExit(child.name, code, tail(child.log_path)))
        return out

    def kill(self, name: str, signum: int = signal.SIGKILL) -> None:
        """Signal one child's whole group (fault injection: the rig expects this exit)."""
        child = self.get(name)
        child.expected_exit = True
        _signal_group(child.process, signum)

    def stop(self, name: str, timeout: float = 5.0) -> int | None:
        child = self.get(name)
        child.expected_exit = True
        return _terminate(child.process, timeout)

    def stop_all(self, timeout: float = 5.0) -> None:
        for child in reversed(self.children):
            child.expected_exit = True
            _signal_group(child.process, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for child in reversed(self.children):
            remaining = max(0.0, deadline - time.monotonic())
            try:
                child.process.wait(remaining)
            except subprocess.TimeoutExpired:
                pass
        for child in self.children:
            # Whatever is left in any group, the child itself or a grandchild, goes now.
            _signal_group(child.process, signal.SIGKILL)
            try:
                child.process.wait(2.0)
            except subprocess.TimeoutExpired:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop_all()


def _signal_group(process: subprocess.Popen, signum: int) -> None:
    try:
        os.killpg(process.pid, signum)
    except (ProcessLookupError, PermissionError):
        pass


def _terminate(process: subprocess.Popen, timeout: float) -> int | None:
    _signal_group(process, signal.SIGTERM)
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        _signal_group(process, signal.SIGKILL)
        return process.wait(2.0)


def tail(path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""
