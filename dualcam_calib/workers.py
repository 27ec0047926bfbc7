"""Independent work on both cores: threads, or a second interpreter.

:func:`parallel_map` runs on threads, for work made of numpy and OpenCV calls that release the
interpreter lock (threads share the inputs without pickling them). :class:`SubprocessWorker` is
a second process, for work that holds the lock (the intrinsic solves, matplotlib). BLAS is held
at one thread in both (one thread is ~100x faster than several fighting over two cores on these
small systems, and a fixed thread count keeps the floating-point sums, hence the results, the
same from run to run).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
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
    """A second interpreter that runs the ``function(*args)`` calls sent to it.

    For work that holds the interpreter lock (solves, matplotlib): threads cannot put it on a
    second core, a process can. The worker is a clean ``python -c`` process importing only
    what it is asked for (not a fork of this process and its threads, and not a re-run of the
    caller's main script), with this package first on its path and BLAS at one thread. Calls
    are length-prefixed pickles over its stdin / stdout (a function travels as a reference,
    its module and name, so it must be importable there); one call at a time.
    """

    def __init__(self, proc: Any) -> None:
        self.proc = proc

    @classmethod
    def start(cls) -> SubprocessWorker | None:
        """A running worker, or None where none can be started."""
        root = str(Path(__file__).resolve().parents[1])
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

    def call(self, function: Callable[..., R], *args: Any) -> R:
        """``function(*args)`` in the worker. The exception it raises there is raised here;
        a worker that cannot take the call or answer it (stopped, closed, an exception that
        does not survive pickling) raises :class:`WorkerError`: the caller decides whether to
        run the call locally or report it."""
        data = pickle.dumps((function, args), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            _send(self.proc.stdin, data)
            status, value = pickle.loads(_receive(self.proc.stdout))
        except (OSError, EOFError, ValueError) as exc:  # a broken pipe, a closed file
            raise WorkerError(f"the worker did not answer: {exc}") from exc
        if status == "raised":
            raise value
        if status != "ok":
            raise WorkerError(value)
        return value

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class WorkerError(Exception):
    """The worker could not run a call or send its outcome back (the message says why)."""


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
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        try:
            call = _receive(inp)
        except EOFError:
            return
        try:
            function, args = pickle.loads(call)
        except Exception as exc:  # e.g. a function this interpreter cannot import
            _send(out, _reply("failed", f"the worker cannot read the call: {type(exc).__name__}: {exc}"))
            continue
        try:
            with threadpool_limits(limits=1, user_api="blas"):
                reply = _reply("ok", function(*args))
        except Exception as exc:  # returned, not raised: the parent raises it
            reply = _reply("raised", exc)
        _send(out, reply)


def _reply(status: str, value: Any) -> bytes:
    """``(status, value)`` pickled; a value that cannot be pickled, or an exception that does
    not unpickle (an ``__init__`` that needs other arguments than ``args``), becomes a
    ``"failed"`` message naming it."""
    try:
        data = pickle.dumps((status, value), protocol=pickle.HIGHEST_PROTOCOL)
        if status == "raised":
            pickle.loads(data)
        return data
    except Exception:
        what = f"{type(value).__name__}: {value}" if status == "raised" else f"a {type(value).__name__}"
        return pickle.dumps(("failed", f"the worker cannot send back {what}"),
                            protocol=pickle.HIGHEST_PROTOCOL)
