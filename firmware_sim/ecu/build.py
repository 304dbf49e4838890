"""Build the simulated ECU with the system C compiler; rebuild only when a source or flag changes.

Targets (all under ``build/ecu/``, git-ignored):

* ``exe``:  ``lap-ecu``, the firmware on SocketCAN or the socketcand TCP client;
* ``lib``:  ``libecu_fake.so``, the core with the fake HAL for the ctypes tests;
* ``asan``: ``libecu_fake_asan.so``, the same with ``-fsanitize=address,undefined``;
* ``fuzz``: ``ecu_fuzz``, a libFuzzer target over the RX path (needs clang).

``python -m firmware_sim.ecu.build`` builds exe and lib; ``... build asan``/``fuzz`` build one;
``python -m firmware_sim.ecu.build fuzz --seconds 60`` builds and runs the fuzzer.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
SRC = HERE / "src"
GEN = HERE / "generated"
BUILD = REPO / "build" / "ecu"

WARN = ["-std=c11", "-pedantic", "-Wall", "-Wextra", "-Werror"]
CORE = ["src/ecu.c", "src/e2e.c", "src/plant.c", "src/limits.c", "src/scd_parse.c", "generated/lap_vehicle.c"]
SANITIZE = ["-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=all"]


class BuildError(RuntimeError):
    """The compiler is missing or rejected the sources."""


@dataclass(frozen=True)
class Target:
    name: str
    output: str
    sources: list[str]
    flags: list[str]
    compiler: str = "gcc"
    libs: list[str] = field(default_factory=lambda: ["-lm"])


TARGETS = {
    "exe": Target("exe", "lap-ecu",
                  CORE + ["src/hal_socketcan.c", "src/hal_socketcand.c", "src/main.c"], WARN + ["-O2", "-g"]),
    "lib": Target("lib", "libecu_fake.so", CORE + ["src/hal_fake.c"], WARN + ["-O2", "-g", "-fPIC", "-shared"]),
    "asan": Target("asan", "libecu_fake_asan.so", CORE + ["src/hal_fake.c"],
                   WARN + ["-O1", "-g", "-fPIC", "-shared"] + SANITIZE),
    "fuzz": Target("fuzz", "ecu_fuzz", CORE + ["src/hal_fake.c", "src/fuzz_rx.c"],
                   WARN + ["-O1", "-g", "-fsanitize=fuzzer,address,undefined", "-fno-omit-frame-pointer",
                           "-fno-sanitize-recover=all"], compiler="clang"),
}


def _inputs() -> list[Path]:
    """Everything a build depends on: all C sources and headers of the ECU."""
    return sorted(list(SRC.glob("*.[ch]")) + list(GEN.glob("*.[ch]")))


def _fingerprint(target: Target, compiler: str) -> str:
    h = hashlib.sha256()
    h.update(" ".join([compiler] + target.flags + target.sources + target.libs).encode())
    for path in _inputs():
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@contextlib.contextmanager
def _lock():
    BUILD.mkdir(parents=True, exist_ok=True)
    with open(BUILD / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)  # tests and lap-ecu may build at the same time
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def find_compiler(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        hint = " (install it: apt-get install -y clang)" if name == "clang" else ""
        raise BuildError(f"C compiler '{name}' not found on PATH{hint}")
    return path


def ensure(name: str, verbose: bool = False) -> Path:
    """Build target `name` if its sources or flags changed; return the output path."""
    target = TARGETS[name]
    compiler = find_compiler(target.compiler)
    out = BUILD / target.output
    stamp = BUILD / (target.output + ".stamp")
    with _lock():
        fp = _fingerprint(target, compiler)
        if out.exists() and stamp.exists() and stamp.read_text() == fp:
            return out
        tmp = out.with_name(out.name + f".tmp{os.getpid()}")
        cmd = [compiler] + target.flags + ["-I", str(SRC), "-I", str(GEN)] + \
              [str(HERE / s) for s in target.sources] + ["-o", str(tmp)] + target.libs
        if verbose:
            print(" ".join(cmd), file=sys.stderr)
        proc = subprocess.run(["nice", "-n", "10"] + cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise BuildError(f"building {target.output} failed:\n{proc.stdout}{proc.stderr}")
        os.replace(tmp, out)  # atomic: a concurrent reader never sees a half-written file
        stamp.write_text(fp)
    return out


def _seed_corpus(corpus: Path) -> None:
    """Valid frame sequences so the fuzzer starts past the CRC check instead of guessing it."""
    from firmware_sim.ecu import frames  # local import: only the fuzz run needs cantools here

    corpus.mkdir(parents=True, exist_ok=True)
    for i, blob in enumerate(frames.fuzz_seeds()):
        (corpus / f"seed{i:02d}").write_bytes(blob)


def run_fuzz(seconds: int, jobs_dir: Path | None = None) -> int:
    binary = ensure("fuzz")
    corpus = (jobs_dir or BUILD) / "fuzz_corpus"
    _seed_corpus(corpus)
    artifacts = BUILD / "fuzz_artifacts"
    artifacts.mkdir(parents=True, exist_ok=True)
    cmd = ["nice", "-n", "10", str(binary), f"-max_total_time={seconds}", "-max_len=1024",
           "-print_final_stats=1", f"-artifact_prefix={artifacts}/", str(corpus)]
    print(" ".join(cmd), flush=True)
    return subprocess.run(cmd).returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build (and fuzz) the simulated ECU.")
    parser.add_argument("targets", nargs="*",
                        help="targets: exe lib asan fuzz (default: exe lib)")
    parser.add_argument("--seconds", type=int, default=0, help="with 'fuzz': run the fuzzer this long")
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    names = args.targets or ["exe", "lib"]
    for name in names:
        if name not in TARGETS:
            parser.error(f"unknown target {name!r}; choose from {', '.join(TARGETS)}")
    try:
        for name in names:
            print(ensure(name, verbose=args.verbose))
        if "fuzz" in names and args.seconds > 0:
            return run_fuzz(args.seconds)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
