"""`ddeval` commands in processes of their own, forked from a warm zygote instead of started as fresh interpreters.

A fresh `python -m ddeval train ...` spends 6-7 CPU-s importing torch and torch._dynamo (the optimizers import it)
before its first step (`ddeval score` of detections 3-5 s more on the devkit), and the engine tests start
about twenty such processes (counted from their call sites). Here each pytest worker starts one zygote on first
use (the standard library's forkserver; it imports torch, torch._dynamo, the devkit and every module of ddeval and
its plugins once, about 10 CPU-s: `_preload`) and every command is a fork of it: a separate process with its own
memory, pid, environment, working directory, stdout/stderr and exit status (-9 after SIGKILL, as `subprocess`
reports it), running `ddeval.cli.main` as `python -m ddeval` does. What a fork does not re-create: a fresh
interpreter's string-hash seed (the forks of one zygote share it) and the torch thread count that a fresh torch
reads from OMP_NUM_THREADS at import (set here from the command's environment with `torch.set_num_threads`).
Fresh interpreters still run where they are the point: torchrun under dist_train.sh (test_tools), `python -m
ddeval --version` (test_packaging_cli), the pipe test of test_cli_errors, and test_sigkill_writers, whose script
patches `ddeval.fileio` before the command modules import it (in a fork of the zygote they are imported already).
"""
from __future__ import annotations

import atexit
import faulthandler
import multiprocessing
import os
import pkgutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import List, Mapping, Optional, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CONTEXT: Optional[multiprocessing.context.BaseContext] = None


def _preload() -> List[str]:
    """The modules the zygote imports, by name: it starts without this folder on its path (Python 3.11's forkserver
    ignores the path it is given), so only installed modules can be named; a name that fails is skipped there."""
    import ddeval
    import ddeval_plugins

    names = ["torch", "torch._dynamo", "nuscenes.nuscenes"]
    for package in (ddeval, ddeval_plugins):
        names += [m.name for m in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
                  if not m.name.endswith("__main__")]
    return names


def _context() -> multiprocessing.context.BaseContext:
    global _CONTEXT
    if _CONTEXT is None:
        _CONTEXT = multiprocessing.get_context("forkserver")
        _CONTEXT.set_forkserver_preload(_preload())
    return _CONTEXT


class CliProcess:
    """`ddeval ARGS` (the global `--quiet` added) in a forked process with environment ``env``, run from the
    repository root. The Popen subset the tests use: pid, poll, wait, send_signal, kill, returncode; `output()`
    gives (stdout, stderr) once it has ended."""

    def __init__(self, args: List[str], env: Mapping[str, str]) -> None:
        self.args = ["--quiet", *args]
        self._files = [tempfile.mkstemp(prefix="ddeval-cli-", suffix=s) for s in (".out", ".err")]
        for fd, _ in self._files:
            os.close(fd)
        paths = tuple(path for _, path in self._files)
        self._process = _context().Process(target=_child, args=(self.args, dict(env), paths),
                                           daemon=False)
        self._process.start()
        self.pid = self._process.pid

    @property
    def returncode(self) -> Optional[int]:
        return self._process.exitcode

    def poll(self) -> Optional[int]:
        return self._process.exitcode

    def wait(self, timeout: Optional[float] = None) -> int:
        self._process.join(timeout)
        if self._process.exitcode is None:
            raise subprocess.TimeoutExpired(["ddeval", *self.args], timeout)
        return self._process.exitcode

    def send_signal(self, sig: int) -> None:
        if self._process.exitcode is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def output(self) -> Tuple[str, str]:
        """(stdout, stderr) of the ended process; its files are removed."""
        texts = []
        for _, path in self._files:
            with open(path, encoding="utf-8", errors="replace") as f:
                texts.append(f.read())
            os.unlink(path)
        return texts[0], texts[1]


def finish(procs: List[CliProcess], timeout: float, check: bool) -> subprocess.CompletedProcess:
    """Wait for the processes of one run; if one fails or the run outlives ``timeout``, kill them all (after a
    timeout each live one first writes its threads' Python stacks to its stderr, SIGUSR1 to `faulthandler`).
    Returns the first non-zero exit status (else 0) and their stdout / stderr joined; AssertionError with them when
    ``check`` and the run failed."""
    deadline = time.time() + timeout
    while any(p.poll() is None for p in procs) and time.time() < deadline:
        if any(p.returncode not in (None, 0) for p in procs):
            break  # a failed rank: the others would wait for it until the collective timeout
        time.sleep(0.02)
    if any(p.poll() is None for p in procs) and time.time() >= deadline:
        for p in procs:  # outlived the timeout: each live process writes its threads' stacks to its stderr
            p.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
    for p in procs:
        p.kill()
    codes = [p.wait(timeout=60) for p in procs]
    outs = [p.output() for p in procs]
    code = next((c for c in codes if c != 0), 0)
    out, err = "".join(o for o, _ in outs), "".join(e for _, e in outs)
    command = f"{len(procs)} x ddeval {' '.join(procs[0].args)}"
    if check and code != 0:
        raise AssertionError(f"{command} -> {code}\n{out[-3000:]}\n{err[-12000:]}")
    return subprocess.CompletedProcess(["ddeval", *procs[0].args], code, out, err)


def run_cli(args: List[str], env: Mapping[str, str], timeout: float = 180,
            check: bool = True) -> subprocess.CompletedProcess:
    """`ddeval ARGS` in a forked process, to its end (`finish`)."""
    return finish([CliProcess(args, env)], timeout, check)


def _child(args: List[str], env: Mapping[str, str], paths: Tuple[str, str]) -> None:
    """In the fork: the command's directory, environment and output files, then the CLI; never returns."""
    os.chdir(ROOT)
    os.environ.clear()
    os.environ.update(env)
    for fd, path in zip((1, 2), paths):
        target = os.open(path, os.O_WRONLY | os.O_TRUNC)
        os.dup2(target, fd)
        os.close(target)
    if env.get("PYTHONUNBUFFERED"):
        sys.stdout.reconfigure(write_through=True)
        sys.stderr.reconfigure(write_through=True)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `finish` asks for the stacks of a run it times out
    code = 1
    try:
        import torch

        torch.set_num_threads(int(env.get("OMP_NUM_THREADS", "1")))  # what a fresh interpreter's torch reads
        sys.argv = ["ddeval", *args]
        from ddeval.cli import main

        code = main(list(args))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - reported as a fresh interpreter would, then exit 1
        import traceback

        traceback.print_exc()
    finally:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
