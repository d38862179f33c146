"""Where the independent rollouts run: this process, a pool of processes, or a Dask cluster.

Almost all of the pipeline's time is independent rollouts of the black box (the optimizer's
perturbed rollouts and ensemble members, the impulse experiments, the Monte Carlo runs). The
numerics hand them to an executor, chosen by the config's ``executor`` section
(:data:`EXECUTORS`)::

    ranges = executor.split(total, steps=N, multiple=50)     # [(lo, hi), ...], one per task
    for part in executor.map(fn, ranges, shared=case):       # results in task order
        ...                                                  # reduced by the caller, in that order

``fn(model, shared, task)`` is a module-level function (it is pickled by reference); ``model``
is the checked black box: in this process the stage's own, on a worker one rebuilt from the
config's model spec (:class:`ModelRef`) and cached per process; a live model is never shipped.
``shared`` is sent once per ``map`` call (a file the pool's processes read once, a Dask
broadcast), ``task`` with each task. A plan of one task runs here, with the stage's model: a
remote executor only starts its workers when a plan has two tasks or more.

Same bits whatever the executor (docs/executors.md): the tasks of a plan are cut on the
granularity the caller gives (50 runs for the Monte Carlo: its statistics blocks and the LQG's
BLAS tiles), every rollout's arithmetic is independent of the rollouts beside it, its random
numbers come from its own child seed, and every sum over rollouts is done by the caller in a
fixed order (:meth:`Executor.map` yields the results in task order, whatever order they finish
in). Where the work ran is therefore not part of any freshness hash.

Failures. A model's own exception in a task comes back as the same exception (a
:class:`~soc_cli.errors.ModelError` naming the call and ``k``); when several tasks fail, the
first in task order is raised, as in-process. A worker process that dies (a crash, the OOM
killer, a kill) loses its task: Dask reschedules it on another worker; the process pool is
rebuilt and the unfinished tasks resubmitted, up to :data:`MAX_RESTARTS` times. Ctrl-C, SIGTERM,
SIGHUP (and any error) close the executor with ``abort``: the pool's processes are terminated, a
LocalCluster is shut down, the tasks on an external scheduler cancelled.

Lifetime (soc_cli/lifetime.py): the pool's forkserver and workers die with this process, on
SIGKILL too (``PR_SET_PDEATHSIG`` down the chain soc -> forkserver -> workers, and a pipe each
worker watches); its shared inputs live in a private directory removed at close (a killed run's
is removed by the next).
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from . import lifetime
from .errors import ConfigError, ModelError

__all__ = ["Executor", "ProcessExecutor", "DaskExecutor", "ExecutorSpec", "EXECUTORS",
           "open_executor", "check_executor", "StepTiming", "time_step", "auto_chunk", "ModelRef", "SpreadModel",
           "blas_thread_count", "cores", "version_mismatch", "plain_to_another_host", "SAME_VERSIONS", "TASK_SECONDS",
           "MAX_RESTARTS"]

# A task's own work, at least (auto chunks). Measured 2026-12 with bench/executors.py on a 2-core
# Linux VM: Dask schedules ~4 ms per task in bulk and a round trip of two tasks takes ~15 ms; a
# process pool ~1 ms.
TASK_SECONDS = 0.1
# Tasks per worker an auto plan aims at (load balance, a lost worker costs little, progress).
TASKS_PER_WORKER = 4
# Bytes per second an auto plan assumes for shipping a task's inputs and results (pickling and a
# pipe or a socket): a task must not cost more to ship than a tenth of its work.
BANDWIDTH = 1e9
# Pool rebuilds after a worker process died, per map call, before giving up.
MAX_RESTARTS = 3

TaskFn = Callable[[Any, Any, Any], Any]


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def blas_thread_count() -> int:
    """BLAS threads per process: ``SOC_BLAS_THREADS`` (default 1), for the stages and the workers."""
    value = os.environ.get("SOC_BLAS_THREADS", "1")
    try:
        threads = int(value)
    except ValueError:
        raise ConfigError(f"SOC_BLAS_THREADS: expected a positive integer, got {value!r}") from None
    if threads < 1:
        raise ConfigError(f"SOC_BLAS_THREADS: expected a positive integer, got {value!r}")
    return threads


# -- timing and the automatic chunk ------------------------------------------------------------


@dataclass(frozen=True)
class StepTiming:
    """What one ``model.step`` call costs: ``call_s + row_s * rows`` seconds."""

    call_s: float
    row_s: float


def time_step(model, x0: np.ndarray, u0: np.ndarray, budget_s: float = 0.05) -> StepTiming:
    """Time ``model.step`` on one row and on a few rows (a warm-up call first).

    ``x0 (n_x,)``, ``u0 (n_u,)``: a representative state and control (the stages give the initial
    state and the control nearest zero within the bounds). Spends about ``budget_s`` on fast
    models; a model whose single row takes a second is timed by that one call.
    """

    def once(rows: int) -> float:
        X = np.repeat(np.asarray(x0, float)[None], rows, axis=0)
        U = np.repeat(np.asarray(u0, float)[None], rows, axis=0)
        t0 = time.perf_counter()
        model.step(X, U, 0)
        return time.perf_counter() - t0

    first = once(1)                       # JIT compilation, caches, a plugin's lazy setup
    if first >= 1.0:
        return StepTiming(0.0, first)
    t1 = min(once(1) for _ in range(max(1, min(5, int(budget_s / 4 / max(first, 1e-6))))))
    # enough rows to see their cost above the call's, within 64 MiB of states
    most = max(2, min(1024, 2**26 // (24 * np.size(x0))))
    rows = int(np.clip(budget_s / 2 / max(t1, 1e-6), 2, most))
    t_rows = min(once(rows) for _ in range(max(1, min(3, int(budget_s / 2 / max(rows * t1, 1e-6))))))
    row_s = max((t_rows - t1) / (rows - 1), 0.0)
    return StepTiming(max(t1 - row_s, 0.0), row_s)


def auto_chunk(timing: StepTiming, total: int, steps: int, workers: int, item_bytes: int = 0) -> int:
    """Rollouts per task (``executor.chunk: auto``) for ``total`` rollouts of ``steps`` steps.

    One task (everything here, in this process) when there is no gain to be had: fewer than two
    workers, less than :data:`TASK_SECONDS` of model work in all, or rollouts that cost more to
    ship (``item_bytes`` each, at :data:`BANDWIDTH`) than a tenth of their work. Otherwise tasks
    of at least :data:`TASK_SECONDS` of work whose fixed cost (the model's per-call time, paid by
    every task) stays below a tenth of it, about :data:`TASKS_PER_WORKER` per worker, never
    fewer tasks than workers, and as many tasks as fill whole waves of the workers.
    """
    per_item = steps * timing.row_s        # the work the tasks divide among themselves
    fixed = steps * timing.call_s          # what every task pays, whatever its size
    if workers < 2 or total * per_item < TASK_SECONDS or per_item <= 10 * item_bytes / BANDWIDTH:
        return total
    smallest = math.ceil(max(TASK_SECONDS, 10 * fixed) / per_item)
    balanced = math.ceil(total / (TASKS_PER_WORKER * workers))
    size = max(1, min(math.ceil(total / workers), max(smallest, balanced)))
    # full waves: a whole multiple of the workers of equal tasks (25 rows on 2 workers: 13 + 12,
    # not 10 + 10 + 5, which takes a second wave for the last 5; a lockstep step call waits for all)
    tasks = max(workers, math.ceil(total / size) // workers * workers)
    return max(1, math.ceil(total / tasks))


# -- the worker's side ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelRef:
    """How a worker rebuilds the stage's model: the config's model spec, the directory its
    factory is resolved against, and the built-in models' step kernel of the main process (so
    that a worker computes with the same arithmetic, docs/models.md "heat1d")."""

    spec: dict
    base_dir: str | None
    kernel: str

    @classmethod
    def of(cls, model) -> "ModelRef":
        from .models import tridiag

        spec = getattr(model, "spec", None)
        if spec is None:
            raise ConfigError("executor.kind: the workers rebuild the model from its config spec, and this model "
                              "was not built by build_model from one; use executor.kind: local")
        return cls(dict(spec), getattr(model, "base_dir", None), tridiag.kernel())

    @property
    def key(self) -> str:
        return json.dumps([self.spec, self.base_dir], sort_keys=True, default=repr)


@dataclass(frozen=True)
class _SharedFile:
    """A ``map`` call's shared input, pickled once into a file the pool's processes read once."""

    path: str
    token: str


class _Worker:
    """What one worker process keeps between tasks: its models and the shared inputs it read."""

    def __init__(self) -> None:
        self.ready = False
        self.models: dict[str, Any] = {}
        self.shared: OrderedDict[str, Any] = OrderedDict()

    def prepare(self) -> None:
        if not self.ready:
            from threadpoolctl import threadpool_limits

            from .models import set_step_threads

            threadpool_limits(blas_thread_count(), user_api="blas")  # for the life of the process
            set_step_threads(1)      # the workers are the parallelism: one thread per model step
            self.ready = True

    def model(self, ref: ModelRef):
        if ref.key not in self.models:
            from .models import build_model

            self.models[ref.key] = build_model(ref.spec, base_dir=ref.base_dir)
        return self.models[ref.key]

    def resolve(self, shared: Any) -> Any:
        if not isinstance(shared, _SharedFile):
            return shared
        if shared.token not in self.shared:
            with open(shared.path, "rb") as fh:
                self.shared[shared.token] = pickle.load(fh)
            while len(self.shared) > 4:
                self.shared.popitem(last=False)
        self.shared.move_to_end(shared.token)
        return self.shared[shared.token]


_WORKER = _Worker()  # per worker process; the main process never fills it


@dataclass(frozen=True)
class _Timed:
    """A worker's task result and the seconds its model spent in ``step`` and ``observe``."""

    value: Any
    model_seconds: float


def run_task(fn: TaskFn, ref: ModelRef, shared: Any, task: Any) -> _Timed:
    """One task on a worker: the model rebuilt (once per process) with the main process's step
    kernel, the shared input resolved, then ``fn(model, shared, task)``; its result with the
    seconds spent inside the model (:meth:`Executor.model_seconds`)."""
    from .models import tridiag

    _WORKER.prepare()
    with tridiag.use_kernel(ref.kernel):
        model = _WORKER.model(ref)
        mark = model.model_seconds
        value = fn(model, _WORKER.resolve(shared), task)
        return _Timed(value, model.seconds_since(mark))


def _init_process(cwd: str, watch) -> None:
    """A pool process: Ctrl-C and a terminal's hangup are the main process's to handle (it
    terminates the pool); it dies with the forkserver (``PR_SET_PDEATHSIG``, the forkserver dies
    with the main process) and when ``watch`` (:func:`~soc_cli.lifetime.parent_watch` of the main
    process) reads end-of-file; relative factory paths resolve against the main process's
    working directory."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    lifetime.die_with_parent()
    lifetime.exit_when_closed(watch)
    try:
        os.chdir(cwd)
    except OSError:
        pass


def step_rows(model, shared: Any, task: tuple) -> np.ndarray:
    """A task of :class:`SpreadModel`: ``model.step`` on a block of rows (``(x, u, k)``, or
    ``(x, u, k, w)`` with a model's disturbance)."""
    return model.step(*task)


# -- the executors -------------------------------------------------------------------------------


class Executor:
    """The in-process executor and the interface of the others.

    Parameters
    ----------
    model : CheckedModel, the stage's black box
    chunk : int or ``"auto"``, rollouts per task (``executor.chunk``)
    probe : ``(x0 (n_x,), u0 (n_u,))``, the state and control the automatic chunk is timed on
    """

    kind = "local"

    def __init__(self, model, chunk: int | str = "auto", probe: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.model = model
        self.chunk = chunk
        self._probe = probe
        self._timing: StepTiming | None = None
        self._planned = [0, 0, 0]     # what split() planned: batches, those cut into tasks, tasks (counts())
        self._worker_model_s = 0.0    # seconds the workers' models spent in step and observe

    @property
    def workers(self) -> int:
        return 1

    def timing(self) -> StepTiming:
        """The model's step timing (measured once, on first need)."""
        if self._timing is None:
            x0, u0 = self._probe if self._probe is not None else (self.model.initial_state(), np.zeros(self.model.n_u))
            self._timing = time_step(self.model, x0, u0)
        return self._timing

    def split(self, total: int, steps: int = 1, multiple: int = 1, item_bytes: int = 0) -> list[tuple[int, int]]:
        """``[lo, hi)`` ranges of ``total`` rollouts of ``steps`` steps each, one per task.

        Every range but the last is a multiple of ``multiple`` long. In-process: one range.
        """
        if total <= 0:
            return []
        size = self._chunk_size(total, steps, item_bytes)
        size = max(multiple, -(-size // multiple) * multiple)
        ranges = [(lo, min(total, lo + size)) for lo in range(0, total, size)]
        self._planned[0] += 1
        if len(ranges) > 1:
            self._planned[1] += 1
            self._planned[2] += len(ranges)
        return ranges

    def counts(self) -> tuple[int, int, int]:
        """``(batches, spread_batches, tasks)`` so far: the batches of rollouts planned, those cut
        into tasks for the workers (the others ran here), and their tasks."""
        batches, spread, tasks = self._planned
        return batches, spread, tasks

    def model_seconds(self) -> float:
        """Seconds spent inside the model's ``step`` and ``observe`` so far: the stage's model in
        this process (:attr:`~soc_cli.models.CheckedModel.model_seconds`) and the workers' models
        on the tasks that came back (summed over workers, so it may exceed the wall time)."""
        return getattr(self.model, "model_seconds", 0.0) + self._worker_model_s

    def describe(self, since: tuple[int, int, int] = (0, 0, 0)) -> str | None:
        """One line on where the batches planned since ``since`` (a :meth:`counts`) ran, or None
        in-process or when none was planned."""
        if self.kind == "local":
            return None
        batches, spread, tasks = (now - then for now, then in zip(self.counts(), since))
        if batches == 0:
            return None
        if spread == 0:
            what = "its batch of rollouts" if batches == 1 else f"all {batches} batches of rollouts"
            why = ("too little model work to repay the workers' start or the shipping; executor.chunk: N "
                   "forces tasks" if self.chunk == "auto" else
                   f"none is larger than one task, executor.chunk = {self.chunk} rollouts")
            return f"executor {self.kind}: {what} ran in this process ({why})"
        rest = "" if spread == batches else f"; the other {batches - spread} ran in this process"
        return (f"executor {self.kind}: {spread} of {batches} batches of rollouts went to "
                f"{self.workers} workers as {tasks} tasks{rest}")

    def _chunk_size(self, total: int, steps: int, item_bytes: int) -> int:
        return total

    def map(self, fn: TaskFn, tasks: Iterable[Any], shared: Any = None,
            done: Callable[[int], None] | None = None) -> Iterator[Any]:
        """``fn(model, shared, task)`` for every task; the results in task order.

        ``done(i)`` is called as task ``i`` finishes (in any order). If tasks fail, the first
        failure in task order is raised (the others' results are dropped).
        """
        tasks = list(tasks)
        results: dict[int, Any] = {}
        failures: dict[int, BaseException] = {}
        upcoming = 0
        completions = self._completions(fn, tasks, shared)
        try:
            for i, ok, value in completions:
                if ok:
                    if isinstance(value, _Timed):   # a worker's result
                        self._worker_model_s += value.model_seconds
                        value = value.value
                    results[i] = value
                    if done is not None:
                        done(i)
                else:
                    failures[i] = value
                while upcoming in results:
                    yield results.pop(upcoming)
                    upcoming += 1
                if upcoming in failures:
                    raise failures[upcoming]
            if failures:   # defensive: every failure is raised in task order above
                raise failures[min(failures)]
        finally:
            completions.close()

    def _completions(self, fn: TaskFn, tasks: list, shared: Any) -> Iterator[tuple[int, bool, Any]]:
        """``(i, True, result)`` or ``(i, False, exception)`` for each task, as they finish."""
        for i, task in enumerate(tasks):
            try:
                value = fn(self.model, shared, task)
            except Exception as err:
                yield i, False, err
                return
            yield i, True, value

    def spread(self):
        """The model, its ``step`` split by rows over the workers where that pays (:class:`SpreadModel`)."""
        return self.model

    def close(self, abort: bool = False) -> None:
        """Release the workers (``abort``: stop them now, for an error or Ctrl-C)."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(abort=exc_type is not None)


class _Remote(Executor):
    """What the process pool and the Dask executor share: chunk planning, the model reference.

    An automatic plan does not start the workers for less work than their start costs
    (``startup_s``, a rough figure per kind): while they are not running, plans are run here and
    the time their tasks would have saved is added up; the first plan that brings the total past
    ``startup_s`` starts them (the ski-rental rule: at most about twice the better choice's time).
    """

    startup_s = 1.0

    def __init__(self, model, workers: int | None, chunk: int | str = "auto",
                 probe: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        super().__init__(model, chunk, probe)
        self._ref = ModelRef.of(model)
        self._workers = workers
        self._forgone = 0.0          # seconds the plans run here would have saved

    def _started(self) -> bool:
        raise NotImplementedError

    def _chunk_size(self, total: int, steps: int, item_bytes: int) -> int:
        if self.chunk != "auto":
            return int(self.chunk)
        timing = self.timing()
        size = auto_chunk(timing, total, steps, self.workers, item_bytes)
        if size < total and not self._started():
            parallel = min(-(-total // size), self.workers)
            self._forgone += total * steps * timing.row_s * (1 - 1 / parallel)
            if self._forgone < self.startup_s:
                return total
        return size

    def spread(self) -> "SpreadModel":
        return SpreadModel(self)


class ProcessExecutor(_Remote):
    """A pool of worker processes on this machine (``forkserver``: the workers do not inherit
    the main process's threads), BLAS single-threaded in each; ``workers`` default: the cores."""

    kind = "processes"
    startup_s = 1.5      # measured: 2 s for the first pool of a process (its forkserver imports soc_cli), 0.4 s after

    def __init__(self, model, workers: int | None = None, chunk: int | str = "auto",
                 probe: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        super().__init__(model, workers, chunk, probe)
        self._pool: ProcessPoolExecutor | None = None
        self._dir: lifetime.PrivateDir | None = None     # the shared inputs' files

    def _started(self) -> bool:
        return self._pool is not None

    @property
    def workers(self) -> int:
        return self._workers or cores()

    def _start(self) -> ProcessPoolExecutor:
        if self._pool is None:
            method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
            context = multiprocessing.get_context(method)
            if method == "forkserver":
                # the workers fork from a server that imported soc_cli once (not the main script);
                # started from this thread, which from the main thread makes it die with soc
                context.set_forkserver_preload(["soc_cli.executors"])
                lifetime.start_forkserver()
            if self._dir is None:     # (stale ones of killed runs are removed first)
                self._dir = lifetime.PrivateDir("soc-executor-")
            self._pool = ProcessPoolExecutor(self.workers, mp_context=context, initializer=_init_process,
                                             initargs=(os.getcwd(), lifetime.parent_watch()))
        return self._pool

    def _share(self, obj: Any) -> _SharedFile | None:
        if obj is None:
            return None
        self._start()
        token = uuid.uuid4().hex
        path = os.path.join(self._dir.path, f"{token}.pickle")
        with open(path, "wb") as fh:
            pickle.dump(obj, fh, protocol=pickle.HIGHEST_PROTOCOL)
        return _SharedFile(path, token)

    def _completions(self, fn: TaskFn, tasks: list, shared: Any) -> Iterator[tuple[int, bool, Any]]:
        ref = self._share(shared)
        todo = dict(enumerate(tasks))
        restarts = 0
        futures: dict = {}
        try:
            while todo:
                pool = self._start()
                futures = {pool.submit(run_task, fn, self._ref, ref, task): i for i, task in todo.items()}
                pending, broken = set(futures), False
                while pending:
                    finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                    for future in finished:
                        err = future.exception()
                        if isinstance(err, BrokenProcessPool):
                            broken = True      # its task is resubmitted to a new pool below
                            continue
                        i = futures[future]
                        del todo[i]
                        yield (i, True, future.result()) if err is None else (i, False, err)
                if broken:
                    restarts += 1
                    self._discard_pool()
                    if restarts > MAX_RESTARTS:
                        raise ModelError(
                            f"executor processes: a worker process died {restarts} times while running tasks "
                            "(a crash in the model, or out of memory); executor.kind: local runs the model in "
                            "this process and shows its own error")
        finally:
            for future in futures:
                future.cancel()
            if ref is not None:
                try:
                    os.unlink(ref.path)
                except OSError:
                    pass

    def _discard_pool(self, terminate: bool = True) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=not terminate, cancel_futures=True)
        if terminate:
            # concurrent.futures cannot stop a running task; its processes are ours to end
            for process in processes:
                if process.is_alive():
                    process.terminate()
            for process in processes:
                process.join(timeout=5)

    def close(self, abort: bool = False) -> None:
        self._discard_pool(terminate=abort)
        if self._dir is not None:
            self._dir.remove()
            self._dir = None


def _distributed():
    """The ``distributed`` module, or the one-line error of the optional extra."""
    try:
        import distributed
    except ImportError:
        raise ConfigError("executor.kind: dask needs the optional extra: pip install 'soc_cli[dask]'") from None
    return distributed


# What a running cluster's workers must share with this process for a local run's bits (checked
# when soc connects; a LocalCluster's workers run this environment).
SAME_VERSIONS = ("python", "numpy", "scipy", "numba", "soc_cli", "cloudpickle")


def version_mismatch(versions: dict) -> str | None:
    """The first worker package of :data:`SAME_VERSIONS` whose version differs from this
    process's, as a phrase, or None; ``versions`` as from ``Client.get_versions``."""
    mine = versions.get("client", {}).get("packages", {})
    for address, info in sorted(versions.get("workers", {}).items()):
        theirs = (info or {}).get("packages", {})
        for name in SAME_VERSIONS:
            if theirs.get(name) != mine.get(name):
                return (f"worker {address} runs {name} {theirs.get(name) or '(not installed)'}, "
                        f"this process {mine.get(name) or '(not installed)'}")
    return None


def _tls_files(tls, base_dir: str | None) -> dict[str, str]:
    """``executor.tls``'s files as Dask's client security keywords, each resolved beside the
    config and checked readable (one ConfigError line naming the key otherwise)."""
    out = {}
    for key, keyword in (("ca_file", "tls_ca_file"), ("cert", "tls_client_cert"), ("key", "tls_client_key")):
        name = getattr(tls, key)
        if name is None:
            continue
        path = os.path.join(base_dir or os.getcwd(), os.path.expanduser(name))
        if not os.path.isfile(path):
            raise ConfigError(f"executor.tls.{key}: no such file {path!r} (a PEM file; relative paths are beside "
                              "the config file)")
        if not os.access(path, os.R_OK):
            raise ConfigError(f"executor.tls.{key}: {path!r} is not readable by this user")
        out[keyword] = path
    return out


def plain_to_another_host(address: str) -> bool:
    """A scheduler address that is neither encrypted nor authenticated (``tcp://``, ``ws://``, no
    scheme) to a host that is not this machine's loopback (a name resolving to loopback only is)."""
    import ipaddress
    import socket

    scheme, _, rest = address.rpartition("://")
    if (scheme or "tcp") not in ("tcp", "ws"):
        return False
    host = rest.rsplit(":", 1)[0] if rest.count(":") == 1 or rest.startswith("[") else rest
    host = host.strip("[]")
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        found = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except (OSError, UnicodeError):
        return True
    return not found or not all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in found)


class DaskExecutor(_Remote):
    """Tasks on a Dask cluster: the scheduler at ``address`` (with ``tls``, the
    ``executor.tls`` section, for a ``tls://`` one), or a LocalCluster of ``workers``
    single-threaded worker processes bound to 127.0.0.1 (started on first need).

    soc's LocalCluster accepts only soc: it speaks TLS with mutual authentication, on a
    self-signed certificate made for it in memory (``Security.temporary()``) and handed to its
    workers at their start, so no other process can connect to its scheduler, nanny or workers;
    they serve nothing over HTTP (no dashboard, no routes); their scratch directory is a private
    one (:class:`~soc_cli.lifetime.PrivateDir`), removed at close.
    """

    kind = "dask"

    def __init__(self, model, workers: int | None = None, address: str | None = None, chunk: int | str = "auto",
                 probe: tuple[np.ndarray, np.ndarray] | None = None, tls=None) -> None:
        super().__init__(model, workers, chunk, probe)
        self.address = address
        self._security = _tls_files(tls, getattr(model, "base_dir", None)) if tls is not None else None
        self._client = None
        self._cluster = None
        self._scratch: lifetime.PrivateDir | None = None
        self._threads: tuple[float, int] | None = None
        # measured: a LocalCluster of 2 workers starts in ~2 s; a running scheduler's workers are
        # there already
        self.startup_s = 2.0 if address is None else 0.0

    def _started(self) -> bool:
        return self._client is not None

    @property
    def workers(self) -> int:
        """Worker threads: the LocalCluster's, or the running cluster's (asked at most every 10 s:
        a plan is made for every step call of the optimizer's rollouts)."""
        if self.address is None:
            return self._workers or cores()
        now = time.monotonic()
        if self._threads is None or now - self._threads[0] > 10.0:
            self._threads = (now, max(1, sum(self._connect().nthreads().values())))
        return self._threads[1]

    def _connect(self):
        if self._client is not None:
            return self._client
        distributed = _distributed()
        if self.address is not None:
            if plain_to_another_host(self.address):
                sys.stderr.write(f"soc: warning: executor.address {self.address!r} is plain TCP to another host: "
                                 "unauthenticated and unencrypted (whoever reaches it can run code in its workers, "
                                 "and read the tasks); a tls:// address with executor.tls secures it\n")
                sys.stderr.flush()
            kwargs = {}
            if self._security is not None:
                kwargs["security"] = distributed.security.Security(require_encryption=True, **self._security)
            try:
                client = distributed.Client(self.address, timeout="10s", **kwargs)
            except (OSError, TimeoutError, ValueError) as err:
                raise ConfigError(f"executor.address: cannot reach a Dask scheduler at {self.address!r} "
                                  f"({type(err).__name__}: {err})") from None
            mismatch = version_mismatch(client.get_versions(packages=list(SAME_VERSIONS)))
            if mismatch is not None:
                client.close()
                raise ConfigError(f"executor.address: {mismatch}; the workers must run this process's versions "
                                  "(their results would not be a local run's bits): install the same environment "
                                  "on them")
            self._client = client
        else:
            # Ctrl-C and a terminal's hangup are the main process's to handle (it shuts the
            # cluster down): the workers are started ignoring SIGINT and SIGHUP, which they
            # inherit (a Ctrl-C or a hangup while they start is dropped)
            import dask

            security = distributed.security.Security.temporary()     # TLS, credentials in memory only
            self._scratch = lifetime.PrivateDir("soc-dask-")
            main = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
            try:
                with lifetime.ignoring_hangup(), dask.config.set({"distributed.scheduler.http.routes": [],
                                                                  "distributed.worker.http.routes": [],
                                                                  "temporary-directory": self._scratch.path}):
                    self._cluster = distributed.LocalCluster(
                        n_workers=self.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        protocol="tls", security=security, local_directory=self._scratch.path,
                        dashboard_address=None, silence_logs=logging.CRITICAL,  # errors come back as exceptions
                        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})      # no fixed port, loopback only
            except BaseException:
                self._scratch.remove()
                self._scratch = None
                raise
            finally:
                if main:
                    signal.signal(signal.SIGINT, previous)
            self._client = distributed.Client(self._cluster, security=security)
        return self._client

    def _completions(self, fn: TaskFn, tasks: list, shared: Any) -> Iterator[tuple[int, bool, Any]]:
        distributed = _distributed()
        client = self._connect()
        todo = dict(enumerate(tasks))
        restarts = 0
        futures: dict = {}
        ref = None
        try:
            while todo:
                # one copy per worker; the scheduler may drop copies (its memory manager), and a
                # worker's death then loses the last: its tasks come back cancelled and are resent
                ref = None if shared is None else client.scatter([shared], broadcast=True, hash=False)[0]
                futures = {client.submit(run_task, fn, self._ref, ref, task, pure=False): i for i, task in todo.items()}
                lost = False
                for future, value in distributed.as_completed(futures, with_results=True, raise_errors=False):
                    i = futures[future]
                    if future.status == "cancelled":
                        lost = True
                        continue
                    del todo[i]
                    if future.status == "finished":
                        yield i, True, value
                        continue
                    err = value[1].with_traceback(value[2])          # (type, exception, traceback)
                    if type(err).__name__ == "KilledWorker":
                        err = ModelError(
                            "executor dask: the workers running a task died repeatedly (a crash in the model, or "
                            "out of memory); executor.kind: local runs the model in this process and shows its "
                            "own error")
                    yield i, False, err
                if lost:
                    restarts += 1
                    if restarts > MAX_RESTARTS:
                        raise ModelError("executor dask: the cluster lost the tasks' inputs "
                                         f"{restarts} times (workers died, or the scheduler restarted)")
        finally:
            unfinished = [f for f in futures if not f.done()]
            if unfinished:
                client.cancel(unfinished)
            if ref is not None:
                client.cancel(ref)

    def close(self, abort: bool = False) -> None:
        client, cluster, scratch = self._client, self._cluster, self._scratch
        self._client = self._cluster = self._scratch = None
        try:
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()
        finally:
            if scratch is not None:
                scratch.remove()


class SpreadModel:
    """The stage's model with its ``step`` calls split by rows over an executor's workers.

    For rollouts that must advance together (the EnKF's members, the perturbed rollouts whose
    products are summed at every step), the work to spread is each step call's rows: a call is
    cut into tasks of rows (:meth:`Executor.split` with one step each, auto: only where a call
    does :data:`TASK_SECONDS` of model work and its rows cost less to ship than to compute) and
    the rows are put back in order. The black box's rows are independent, so the bits are those
    of one call. ``observe`` runs here.
    """

    def __init__(self, executor: Executor) -> None:
        self._executor = executor
        self._model = model = executor.model
        self.n_x, self.n_u, self.n_y, self.dt = model.n_x, model.n_u, model.n_y, model.dt
        self.n_w = getattr(model, "n_w", None)
        self.label = model.label
        self._row_bytes = 8 * (2 * model.n_x + model.n_u)

    def initial_state(self) -> np.ndarray:
        return self._model.initial_state()

    def step(self, x: np.ndarray, u: np.ndarray, k: int, w: np.ndarray | None = None) -> np.ndarray:
        ranges = self._executor.split(x.shape[0], steps=1, item_bytes=self._row_bytes)
        if len(ranges) <= 1:
            return self._model.step(x, u, k) if w is None else self._model.step(x, u, k, w)
        tasks = [(x[lo:hi], u[lo:hi], k) if w is None else (x[lo:hi], u[lo:hi], k, w[lo:hi]) for lo, hi in ranges]
        parts = self._executor.map(step_rows, tasks)
        out = np.concatenate(list(parts))
        # observe() names the time of the state it is given (CheckedModel keeps it from step)
        stepped_to = getattr(self._model, "stepped_to", None)
        if stepped_to is not None:
            stepped_to(k + 1)
        return out

    def observe(self, x: np.ndarray) -> np.ndarray:
        return self._model.observe(x)

    def performance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The model's performance outputs (here, as ``observe``)."""
        return self._model.performance(x, u)

    @property
    def n_z(self) -> int:
        return self._model.n_z

    def __reduce__(self):
        raise TypeError("a live model is never shipped to the workers: they rebuild it from its spec "
                        "(a controller that steps the model gives a with_model(model) copy)")


# -- the registry --------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExecutorSpec:
    """One kind of executor.

    Attributes
    ----------
    make : ``(section, model, probe) -> Executor``, from the config's ``executor`` section
    remote : runs tasks in other processes (``workers``, ``chunk`` apply)
    extra : the optional dependency it needs (``pip install 'soc_cli[extra]'``), or None
    summary : one line for the docs
    """

    make: Callable[[Any, Any, Any], Executor]
    remote: bool
    extra: str | None
    summary: str


EXECUTORS: dict[str, ExecutorSpec] = {
    "local": ExecutorSpec(lambda s, model, probe: Executor(model, "auto", probe), remote=False, extra=None,
                          summary="in this process, vectorized over rollouts (the default)"),
    "processes": ExecutorSpec(lambda s, model, probe: ProcessExecutor(model, s.workers, s.chunk, probe),
                              remote=True, extra=None,
                              summary="a pool of worker processes on this machine (workers: default the cores)"),
    "dask": ExecutorSpec(lambda s, model, probe: DaskExecutor(model, s.workers, s.address, s.chunk, probe,
                                                              tls=getattr(s, "tls", None)),
                         remote=True, extra="dask",
                         summary="a Dask cluster: a scheduler's address, or a LocalCluster on 127.0.0.1"),
}


def check_executor(section) -> None:
    """What can be checked before any work: the optional extra of the executor is installed
    (found, not imported: a run that never needs a cluster does not pay for the import)."""
    if EXECUTORS[section.kind].extra == "dask":
        if not _found("distributed"):
            _distributed()
        if section.address is None and not _found("cryptography"):
            raise ConfigError("executor.kind: dask's LocalCluster speaks TLS on a certificate made for it, which "
                              "needs the package cryptography: pip install 'soc_cli[dask]'")


def _found(module: str) -> bool:
    """``module`` can be imported (found, not imported)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):   # a broken or blocked installation
        return False


def open_executor(section, model, probe: tuple[np.ndarray, np.ndarray] | None = None) -> Executor:
    """The executor of a config's ``executor`` section for ``model`` (workers start on first need).

    ``probe``: the state and control ``(x0, u0)`` the automatic chunk is timed on.
    """
    check_executor(section)
    return EXECUTORS[section.kind].make(section, model, probe)
