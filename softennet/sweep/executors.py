"""Executors: where :func:`softennet.sweep.worker.run_task` runs. One interface, three kinds (their
names and factories are registered in :data:`softennet.registry.EXECUTORS`).

Every executor is an :class:`Executor` (a ``typing.Protocol``): ``name``, ``slots`` (tasks it runs at
once), ``submit(task: Task)``, ``wait(timeout, on_progress=None) -> list[TaskResult]`` (results of the
tasks that finished, possibly none; ``on_progress()`` is called while a task trains in this process),
``running() -> list[str]`` (ids in flight) and ``shutdown(interrupt: bool) -> list[TaskResult]`` (the
results of the tasks it stopped).

- ``inline``: in this process, one at a time (debugging; a traceback is one ``pdb`` away).
- ``local``: a pool of worker processes (``workers``), one fresh process per variant started from a
  forkserver that has torch already imported; CPU threads are divided among the workers
  (``threads = cpus // workers``) and with several CUDA devices each worker slot gets its own
  (``CUDA_VISIBLE_DEVICES``). Workers die with the sweep process (a watchdog thread in each), so a
  ``kill -9`` of the sweep leaves stale leases that the next run takes over.
- ``ray``: one Ray task per variant with the spec's ``num_cpus``/``num_gpus``; joins the cluster at
  ``address`` (or ``RAY_ADDRESS``), or starts a local one when asked (``start_local``).
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import replace
from typing import Optional, Protocol, runtime_checkable

from softennet.errors import UserError
from softennet.registry import EXECUTORS
from softennet.sweep.lease import pid_alive, pid_start_time
from softennet.sweep.state import Outcome
from softennet.sweep.worker import ProgressHook, Task, TaskResult, run_task

FORWARDED_ENV = ("SOFTENNET_CACHE", "SOFTENNET_UCL2019")


def cuda_devices() -> list[str]:
    """CUDA device ids visible to this process, found without importing torch."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [d.strip() for d in env.split(",") if d.strip() and d.strip() != "-1"]
    if shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout
        except (OSError, subprocess.SubprocessError):
            return []
        return [str(i) for i, line in enumerate(l for l in out.splitlines() if l.startswith("GPU "))]
    return []


@runtime_checkable
class Executor(Protocol):
    """What the scheduler needs of an executor (see the module docstring)."""

    name: str
    slots: int

    def submit(self, task: Task) -> None: ...

    def wait(self, timeout: float, on_progress: Optional[ProgressHook] = None) -> list[TaskResult]: ...

    def running(self) -> list[str]: ...

    def shutdown(self, interrupt: bool = False) -> list[TaskResult]: ...


def _crash_result(task_id: str, error: str) -> TaskResult:
    return TaskResult(task_id, Outcome.CRASHED, error=error)


# ---------------------------------------------------------------------------------------------


class InlineExecutor:
    """Runs each variant in this process when :meth:`wait` is called."""

    name = "inline"

    def __init__(self, threads: Optional[int] = None):
        self.slots = 1
        self.threads = threads
        self._queue: list[Task] = []

    def submit(self, task: Task) -> None:
        self._queue.append(replace(task, threads=task.threads or self.threads))

    def running(self) -> list[str]:
        return [t.id for t in self._queue]

    def wait(self, timeout: float, on_progress: Optional[ProgressHook] = None) -> list[TaskResult]:
        """Run the next task to its end (``on_progress()`` refreshes the display meanwhile)."""
        if not self._queue:
            time.sleep(timeout)
            return []
        task = self._queue.pop(0)
        with contextlib.redirect_stdout(sys.stderr):  # stdout is for the command's own (JSON) output
            result = run_task(task, on_progress=on_progress)
        if result.outcome == Outcome.INTERRUPTED:
            raise KeyboardInterrupt
        return [result]

    def shutdown(self, interrupt: bool = False) -> list[TaskResult]:
        self._queue.clear()
        return []


# ---------------------------------------------------------------------------------------------


def _die_with_sweep(sweep_pid: int, sweep_start: Optional[str], interval: float = 0.5) -> None:
    """Kill this worker as soon as the sweep process is gone (e.g. ``kill -9``), like a child in
    its process group would be, so its lease goes stale and the next ``sweep run`` resumes the run.

    ``PR_SET_PDEATHSIG`` alone is not enough: a forkserver child's parent is the forkserver, which
    itself stays alive while its children hold its "alive" pipe. So a daemon thread watches the
    sweep's pid (and start time, against pid reuse)."""
    import threading


    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: the forkserver's death
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            time.sleep(interval)
            if not pid_alive(sweep_pid, sweep_start):
                os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="sweep-watchdog", daemon=True).start()


def _raise_interrupt(signum, frame):
    """SIGINT/SIGTERM in a worker: raise KeyboardInterrupt once (train stops, the worker records
    ``interrupted``); later signals are ignored so they cannot cut that bookkeeping short."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def _child_main(task: Task, conn, env: dict, sweep_pid: int, sweep_start: Optional[str]) -> None:
    _die_with_sweep(sweep_pid, sweep_start)
    os.dup2(2, 1)  # a worker's prints (e.g. the phantom renderer's bar) must not mix into `--json` output
    os.environ.update(env)
    signal.signal(signal.SIGINT, _raise_interrupt)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        result = run_task(task)
    except BaseException as exc:  # run_task records failures itself; this is the store failing
        result = TaskResult(task.id, Outcome.FAILED, error=f"{type(exc).__name__}: {exc}",
                            traceback=traceback.format_exc())
    try:
        conn.send(result)
    finally:
        conn.close()


class LocalExecutor:
    """A pool of ``workers`` worker processes on this machine."""

    name = "local"

    def __init__(self, workers: int = 1, cpus: Optional[int] = None, preload: bool = True):
        if workers < 1:
            raise UserError(f"--workers: expected a positive number of workers, got {workers}")
        self.slots = workers
        if cpus is None:
            cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        self.threads = max(1, int(cpus) // workers)
        self.devices = cuda_devices()
        self._ctx = mp.get_context("forkserver")
        if preload:
            self._ctx.set_forkserver_preload(["torch", "softennet.training.train"])
        self._pid = os.getpid()
        self._pid_start = pid_start_time(self._pid)
        self._free = list(range(workers))
        self._procs: dict[str, tuple] = {}  # id -> (process, connection, slot)

    def _env(self, slot: int) -> dict:
        env = {"OMP_NUM_THREADS": str(self.threads), "MKL_NUM_THREADS": str(self.threads)}
        if self.devices:
            env["CUDA_VISIBLE_DEVICES"] = self.devices[slot % len(self.devices)]
        return env

    def submit(self, task: Task) -> None:
        if not self._free:
            raise RuntimeError("LocalExecutor.submit: no free worker slot")
        slot = self._free.pop(0)
        task = replace(task, threads=task.threads or self.threads)
        recv, send = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_child_main, args=(task, send, self._env(slot), self._pid, self._pid_start),
                                 name=f"softennet-sweep-{task.id}")
        proc.start()
        send.close()
        self._procs[task.id] = (proc, recv, slot)

    def running(self) -> list[str]:
        return list(self._procs)

    def wait(self, timeout: float, on_progress: Optional[ProgressHook] = None) -> list[TaskResult]:
        """Results of the workers that finished within ``timeout`` s (progress is in their files)."""
        if not self._procs:
            time.sleep(timeout)
            return []
        handles = [h for proc, conn, _ in self._procs.values() for h in (proc.sentinel, conn)]
        mp.connection.wait(handles, timeout)
        results = []
        for rid, (proc, conn, slot) in list(self._procs.items()):
            result = None
            if conn.poll():
                try:
                    result = conn.recv()
                except (EOFError, OSError):
                    result = None
                    proc.join(timeout=10)
            if result is None and proc.is_alive():
                continue
            proc.join(timeout=60)
            if result is None:
                code = proc.exitcode
                why = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                result = _crash_result(rid, f"worker process {proc.pid} died without a result ({why})")
            conn.close()
            del self._procs[rid]
            self._free.append(slot)
            results.append(result)
        return results

    def shutdown(self, interrupt: bool = False, grace_s: float = 30.0) -> list[TaskResult]:
        """Stop the workers (Ctrl-C each, then terminate after ``grace_s``); return their results."""
        if interrupt:
            for proc, _, _ in self._procs.values():
                if proc.is_alive():
                    try:
                        os.kill(proc.pid, signal.SIGINT)
                    except ProcessLookupError:
                        pass
        results = []
        deadline = time.time() + grace_s
        while self._procs and time.time() < deadline:
            results += self.wait(0.5)
        for rid, (proc, conn, slot) in list(self._procs.items()):
            proc.terminate()
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join()
            results.append(_crash_result(rid, "worker terminated at shutdown"))
            del self._procs[rid]
        return results


# ---------------------------------------------------------------------------------------------


def _ray_entry(task: Task) -> TaskResult:
    # ray.cancel(force=False) raises KeyboardInterrupt in here: run_task records "interrupted"
    return run_task(task)


class RayExecutor:
    """One Ray task per variant (``num_cpus``/``num_gpus`` per task)."""

    name = "ray"

    def __init__(self, address: Optional[str] = None, start_local: bool = False, num_cpus: Optional[int] = None,
                 task_cpus: float = 1.0, task_gpus: float = 0.0, max_parallel: Optional[int] = None,
                 object_store_mb: int = 256):
        try:
            import ray
        except ImportError:
            raise UserError("--executor ray: Ray is not installed (pip install 'softennet[ray]')") from None
        self._ray = ray
        if not address and not start_local:
            address = os.environ.get("RAY_ADDRESS")
        # the variables the data layer reads travel with the tasks (workers may run on other hosts)
        env_vars = {k: os.environ[k] for k in FORWARDED_ENV if os.environ.get(k)}
        runtime_env = {"env_vars": env_vars} if env_vars else None
        if address:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, runtime_env=runtime_env)
            self._owns = False
        elif start_local:  # an explicit request for a local cluster wins over $RAY_ADDRESS
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, ignore_reinit_error=True,
                     log_to_driver=False, object_store_memory=object_store_mb * 1024 * 1024,
                     runtime_env=runtime_env)
            self._owns = True
        else:
            raise UserError("--executor ray: no cluster to join: set RAY_ADDRESS, pass --address HOST:PORT, "
                            "or pass --ray-local to start a local one")
        total = float(ray.cluster_resources().get("CPU", 1.0))
        self.slots = max_parallel or max(1, int(total // task_cpus))
        self.threads = max(1, int(task_cpus))
        self._remote = ray.remote(_ray_entry).options(num_cpus=task_cpus, num_gpus=task_gpus, max_retries=0)
        self._refs: dict = {}  # ObjectRef -> id

    def submit(self, task: Task) -> None:
        ref = self._remote.remote(replace(task, threads=task.threads or self.threads))
        self._refs[ref] = task.id

    def running(self) -> list[str]:
        return list(self._refs.values())

    def wait(self, timeout: float, on_progress: Optional[ProgressHook] = None) -> list[TaskResult]:
        """Results of the tasks that finished within ``timeout`` s (progress is in their files)."""
        if not self._refs:
            time.sleep(timeout)
            return []
        ready, _ = self._ray.wait(list(self._refs), num_returns=len(self._refs), timeout=timeout)
        results = []
        for ref in ready:
            rid = self._refs.pop(ref)
            try:
                results.append(self._ray.get(ref))
            except Exception as exc:  # the worker died (RayTaskError, WorkerCrashedError, cancelled)
                results.append(_crash_result(rid, f"ray task failed: {type(exc).__name__}: {exc}"))
        return results

    def shutdown(self, interrupt: bool = False, grace_s: float = 30.0) -> list[TaskResult]:
        results = []
        if interrupt:
            for ref in list(self._refs):
                self._ray.cancel(ref, force=False)  # KeyboardInterrupt inside the task
            deadline = time.time() + grace_s
            while self._refs and time.time() < deadline:
                results += self.wait(0.5)
            for ref in list(self._refs):
                self._ray.cancel(ref, force=True)
                results.append(_crash_result(self._refs.pop(ref), "ray task cancelled at shutdown"))
        if self._owns:
            self._ray.shutdown()
        return results


def inline_executor(workers: int = 1, address: Optional[str] = None, ray_local: bool = False,
                    ray_cpus: Optional[int] = None, resources=None) -> Executor:
    """The ``inline`` executor (its registry factory; the options are the other kinds')."""
    return InlineExecutor()


def local_executor(workers: int = 1, address: Optional[str] = None, ray_local: bool = False,
                   ray_cpus: Optional[int] = None, resources=None) -> Executor:
    """The ``local`` executor: ``workers`` worker processes."""
    return LocalExecutor(workers=workers)


def ray_executor(workers: int = 1, address: Optional[str] = None, ray_local: bool = False,
                 ray_cpus: Optional[int] = None, resources=None) -> Executor:
    """The ``ray`` executor: tasks of ``resources`` (a ResourcesSpec) on the cluster at ``address``."""
    cpus = getattr(resources, "num_cpus", 1.0)
    gpus = getattr(resources, "num_gpus", 0.0)
    return RayExecutor(address=address, start_local=ray_local, num_cpus=ray_cpus, task_cpus=cpus,
                       task_gpus=gpus, max_parallel=workers if workers and workers > 1 else None)


def make_executor(kind: str, workers: int = 1, address: Optional[str] = None, ray_local: bool = False,
                  ray_cpus: Optional[int] = None, resources=None) -> Executor:
    """Build the executor named ``kind`` (a name of :data:`softennet.registry.EXECUTORS`)."""
    factory = EXECUTORS.load(kind, where="--executor")
    return factory(workers=workers, address=address, ray_local=ray_local, ray_cpus=ray_cpus, resources=resources)
