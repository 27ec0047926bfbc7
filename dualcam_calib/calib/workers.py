"""Independent solves on both cores.

Threads, not processes: the solves are numpy and OpenCV calls, which release the interpreter
lock, and threads share the inputs without pickling them. BLAS is held at one thread for the
whole parallel section (one thread is ~100x faster than several fighting over two cores on
these small systems, and a fixed thread count keeps the floating-point sums, hence the
results, the same from run to run).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

T = TypeVar("T")
R = TypeVar("R")


def worker_count() -> int:
    """Threads for independent solves: the machine's cores, at most 2 (the rig's two cameras,
    or the folds of one camera, rarely give more independent work of similar size)."""
    return max(1, min(os.cpu_count() or 1, 2))


def parallel_map(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """``[fn(x) for x in items]``, in order, on :func:`worker_count` threads; the first
    exception (in ``items`` order) is raised."""
    with threadpool_limits(limits=1, user_api="blas"):
        if len(items) < 2 or worker_count() == 1:
            return [fn(x) for x in items]
        with ThreadPoolExecutor(max_workers=worker_count()) as pool:
            return list(pool.map(fn, items))


class SubprocessWorker:
    """A second interpreter that runs ``module.function(*args)`` calls sent to it.

    For work that holds the interpreter lock (solves, matplotlib): threads cannot put it on a
    second core, a process can. The worker is a clean ``python -c`` process importing only
    what it is asked for (not a fork of this process and its threads, and not a re-run of the
    caller's main script), with this package first on its path and BLAS at one thread. Calls
    are length-prefixed pickles over its stdin / stdout; one call at a time.
    """

    def __init__(self, proc: Any) -> None:
        self.proc = proc

    @classmethod
    def start(cls) -> SubprocessWorker | None:
        """A running worker, or None where none can be started."""
        import subprocess
        import sys
        from pathlib import Path

        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [root, *filter(None, [os.environ.get("PYTHONPATH")])]),
            OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        try:
            proc = subprocess.Popen(
                [sys.executable, "-c", f"from {__name__} import _serve; _serve()"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
        except OSError:
            return None
        return cls(proc)

    def call(self, module: str, function: str, *args: Any) -> Any:
        """``module.function(*args)`` in the worker; its exception is raised here as
        :class:`WorkerError` (the caller decides: run it locally, or report it)."""
        import pickle

        _send(self.proc.stdin, pickle.dumps((module, function, args), protocol=pickle.HIGHEST_PROTOCOL))
        status, value = pickle.loads(_receive(self.proc.stdout))
        if status != "ok":
            raise WorkerError(value)
        return value

    def close(self) -> None:
        import contextlib
        import subprocess

        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class WorkerError(Exception):
    """A call failed in the worker: ``args[0]`` is ``(exception type name, message)``."""


def _send(stream: Any, data: bytes) -> None:
    stream.write(len(data).to_bytes(8, "little") + data)
    stream.flush()


def _receive(stream: Any) -> bytes:
    head = stream.read(8)
    if len(head) < 8:
        raise EOFError("the worker stopped")
    n = int.from_bytes(head, "little")
    data = stream.read(n)
    if len(data) < n:
        raise EOFError("the worker stopped")
    return data


def _serve() -> None:
    """The worker's loop (see :class:`SubprocessWorker`): until its input closes."""
    import importlib
    import pickle
    import sys

    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        try:
            module, function, args = pickle.loads(_receive(inp))
        except EOFError:
            return
        try:
            with threadpool_limits(limits=1, user_api="blas"):
                reply: tuple[str, Any] = ("ok", getattr(importlib.import_module(module), function)(*args))
        except Exception as exc:  # returned, not raised: the parent decides
            reply = ("error", (type(exc).__name__, getattr(exc, "detail", None) or str(exc)))
        _send(out, pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
