"""Start, watch and always clean up the rig's child processes.

Each child runs in its own session (process group), with stdout and stderr in a log file, so the
rig can signal a child together with anything it started, and nothing outlives the rig: on a
normal end, on Ctrl-C, on SIGTERM and when a child crashes, `stop_all()` sends SIGTERM to every
group in reverse start order, waits, then SIGKILLs what is left.

A child started with `control=True` (lock-step, `lap-rig --fast`) gets pipes instead: the rig
writes clock commands to its stdin (`Child.send`) and a reader thread copies every line of its
stdout and stderr into the same log file and onto `Child.lines`, where the master waits for
its answers (`Child.expect`). Those pipes carry clock control only; the data goes over the bus.
"""
from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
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
    killed: bool = False  # set by kill(): a fault injected on purpose, not a stop
    lines: queue.Queue | None = None  # control=True: its output, line by line (also in the log)
    reader: threading.Thread | None = None

    def send(self, line: str) -> None:
        """One command line to a control child's stdin; ChildGone when it cannot take it."""
        try:
            self.process.stdin.write(line + "\n")
            self.process.stdin.flush()
        except (BrokenPipeError, OSError, ValueError) as exc:
            raise ChildGone(self, f"{self.name} no longer reads its stdin ({exc.__class__.__name__})") from None

    def expect(self, pattern: re.Pattern, timeout_s: float, alive=lambda: None) -> re.Match:
        """The next output line matching `pattern` (others are skipped; they are in the log).
        ChildGone when the child exits first or the wait times out; `alive()` is called while
        waiting and may raise to abort (a stop request, another child's crash)."""
        end = time.monotonic() + timeout_s
        while True:
            try:
                line = self.lines.get(timeout=0.05)
            except queue.Empty:
                alive()
                if self.lines.empty() and self.reader is not None and not self.reader.is_alive():
                    raise ChildGone(self, f"{self.name} exited with code {self.process.poll()}") from None
                if time.monotonic() > end:
                    raise ChildGone(self, f"{self.name} did not answer within {timeout_s:.0f} s") from None
                continue
            m = pattern.search(line)
            if m:
                return m
            if line.startswith("error:"):
                raise ChildGone(self, f"{self.name} refused a command: {line.strip()}")

    def close_stdin(self) -> None:
        if self.process.stdin is not None:
            try:
                self.process.stdin.close()
            except OSError:
                pass


class ChildGone(RuntimeError):
    """A control child exited, refused or did not answer while the master waited for it."""

    def __init__(self, child: Child, message: str):
        super().__init__(message)
        self.child = child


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
              cwd: str | None = None, control: bool = False) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        if control:
            process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.PIPE,
                                       env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, cwd=cwd,
                                       start_new_session=True, text=True, bufsize=1, errors="replace")
            child = Child(name, argv, process, log_path, critical, lines=queue.Queue())
            child.reader = threading.Thread(target=_tee, args=(process.stdout, log_path, child.lines),
                                            name=f"tee-{name}", daemon=True)
            open(log_path, "wb").close()
            child.reader.start()
        else:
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
        child.expected_exit = child.killed = True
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


def _tee(stream, log_path: Path, lines: queue.Queue) -> None:
    """Every line of a control child's output into its log file (flushed) and onto `lines`."""
    with open(log_path, "a", encoding="utf-8", errors="replace") as log:
        for line in stream:
            log.write(line)
            log.flush()
            lines.put(line)
    stream.close()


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
