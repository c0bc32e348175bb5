"""The action expert in a worker process: the control loop's interpreter never runs inference (no ROS here).

The executor's 30 Hz loop (ruckig, validation, holds, publishing) shares nothing with the expert but two pipes:
``ExpertWorker.submit(job)`` returns a ``Future`` at once; a sender thread writes the job to the worker (a write
that blocks on a stopped worker blocks that thread, never the loop), a monitor thread reads the answers and
resolves the futures. The worker is a ``multiprocessing`` *spawn* child (a fresh interpreter: no fork of the
control process's threads or DDS state) that loads the policy from the same spec as the node
(``policy_spec.load_policies``), warms it up, says ``ready`` and then answers jobs one at a time.

Faults are the monitor's, and each ends the waiting future with an ``ExpertWorkerError`` naming it, so the
controller holds (``expert_error``, the message in its log) and asks for a new plan while the worker restarts:
- stalled: no answer ``timeout_s`` after a job reached the worker while it made no progress (stopped by SIGSTOP,
  or blocked: no CPU time in the last ``timeout_s``, read from /proc), or no answer after ``hung_s`` at all (a
  busy loop): killed. A worker that is only slow (a loaded machine: it computes, but gets little CPU) is waited
  for until ``hung_s``: killing it would cost a model load on the same starved cores;
- died: the process is gone (SIGKILL, a crash, an out-of-memory kill), its exit code in the message;
- failed: the policy raised; the worker goes on (no restart).
NaN actions come back as they are: the controller refuses them (``nan_action``). Restarts back off (1 s doubling to
10 s) while a worker keeps dying before it is ready; jobs submitted meanwhile wait for the new one.

Scheduling: the worker sets its niceness to ``spec.nice`` (lowering a priority is allowed to anyone; it never
raises the one it inherits) before it starts any thread; ``raise_priority`` gives the control process a higher one
where the OS allows it (a negative nice, or SCHED_FIFO, needs CAP_SYS_NICE).
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wayvla_core.control.controller import ExpertResult
from wayvla_core.types import Observation, Waypoint, blank_observation


class ExpertWorkerError(RuntimeError):
    """The expert worker stalled, died or failed on a job: the message says which and what happens next."""


@dataclass(frozen=True)
class WorkerSpec:
    """What the worker loads: the node's policy parameters (a spec of ``wayvla_core.policy_spec``)."""

    checkpoint: str
    profile: str = "dual_arm"
    seed: int = 0
    torch_threads: int = 1
    steps: int = 0  # Euler steps; 0 = the checkpoint's
    nice: int = 10  # the worker's niceness (absolute; never above the priority it inherits): below the control loop
    delay: Any = None  # an object with sleep_after(work_s) -> ms (wayvla_ros.latency.LatencyInjection), or None
    warmup: bool = True  # one expert call on a blank observation before saying ready
    compile: str = "eager"  # the expert's Euler steps: eager / step / loop (torch.compile) / onnx, in the warm-up


@dataclass
class WorkerJob:
    """One expert call, picklable: the cameras (H, W, 3) uint8, the instruction, the start state and the
    waypoint; ``gripper_closed`` is the commanded gripper state (None: the measured widths decide)."""

    images: dict[str, np.ndarray]
    instruction: str
    state: np.ndarray
    waypoint: Waypoint
    gripper_closed: np.ndarray | None = None
    stamp_s: float = 0.0


@dataclass
class _Pending:
    future: Future
    job: WorkerJob
    submitted_s: float
    gen: int = -1  # the worker generation it was sent to (-1: not sent yet)
    sent_s: float = 0.0


@dataclass
class WorkerStats:
    started: int = 0  # worker processes started (1 + restarts)
    stalls: int = 0
    deaths: int = 0
    failures: int = 0
    answered: int = 0
    events: list[str] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)  # per answer: the call inside the worker
    round_trip_ms: list[float] = field(default_factory=list)  # per answer: submit -> result in this process

    def summary(self) -> str:
        """One line: answers, median compute and round trip (their gap is queueing, pipes and waiting for a core)."""
        if not self.compute_ms:
            return f"expert worker: {self.answered} answers"
        c, r = np.median(self.compute_ms), np.median(self.round_trip_ms)
        return (f"expert worker: {self.answered} answers, compute median {c:.1f} ms, round trip median {r:.1f} ms; "
                f"{self.started} started, {self.stalls} stalls, {self.deaths} deaths, {self.failures} failures")


# --- the worker process ------------------------------------------------------------------------------------------
def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the thread that started it (the parent's monitor) ends, e.g. with the
    parent killed: a killed node leaves no orphan computing."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def warm_up(policy: Any, profile: Any) -> None:
    """One expert call on a blank observation (a model's policy; others have nothing to warm): the first call's
    allocations, and the compilation where ``policy.compile()`` was asked for, happen here, not on a segment."""
    cfg = getattr(getattr(policy, "model", None), "cfg", None)
    if cfg is None:
        return
    obs = blank_observation(cfg, profile)
    policy.actions(obs, None, obs.state, Waypoint(obs.state[: profile.n_config],
                                                  np.zeros(profile.n_gripper, dtype=bool), 8))


def _worker_main(conn: Any, spec: WorkerSpec) -> None:
    _die_with_parent()
    with contextlib.suppress(OSError):  # before any thread exists: torch's threads inherit it
        os.setpriority(os.PRIO_PROCESS, 0, max(spec.nice, os.getpriority(os.PRIO_PROCESS, 0)))
    try:
        from wayvla_core.policy_spec import load_policies
        from wayvla_core.profiles import get_profile

        policy = load_policies(spec.checkpoint, ("executor",), spec.profile, spec.seed)["executor"]
        torch = sys.modules.get("torch")  # a model's policy imported it; a scripted one need not
        if torch is not None:
            torch.set_num_threads(max(1, spec.torch_threads))
        if spec.steps and hasattr(policy, "steps"):
            policy.steps = spec.steps
        profile = get_profile(spec.profile)
        cameras = getattr(policy, "cameras", None) or getattr(getattr(policy, "model", None), "cfg", None).cameras
        if spec.compile != "eager" and hasattr(policy, "compile"):
            policy.compile(spec.compile)
        if spec.warmup:
            warm_up(policy, profile)
        conn.send(("ready", {"pid": os.getpid(), "cameras": list(cameras), "steps": getattr(policy, "steps", None),
                             "policy": type(policy).__name__, "nice": os.nice(0),
                             "compiled": getattr(policy, "compile_status", "n/a (no model)")}))
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which decides
        with contextlib.suppress(Exception):
            conn.send(("fatal", repr(e)))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if msg is None:
            return
        job_id, job = msg
        t0 = time.perf_counter()
        try:
            obs = Observation(job.images, job.state, job.instruction, job.stamp_s, gripper_closed=job.gripper_closed)
            actions = np.asarray(policy.actions(obs, job.instruction, job.state, job.waypoint), dtype=np.float64)
            compute_ms = 1000.0 * (time.perf_counter() - t0)
            if spec.delay is not None:
                spec.delay.sleep_after(time.perf_counter() - t0)
            conn.send(("result", job_id, actions, compute_ms))
        except Exception as e:  # noqa: BLE001 - a failed call is an answer, the worker goes on
            with contextlib.suppress(Exception):
                conn.send(("error", job_id, repr(e)))


# --- the control process's side --------------------------------------------------------------------------------
class ExpertWorker:
    """The expert behind ``submit(job) -> Future[ExpertResult]``, in a worker process that is restarted on faults.

    ``timeout_s``: an answer later than this after the job reached the worker is a stall. ``start_timeout_s``:
    a worker not ready by then is killed and started again. ``log`` gets one line per event (start, ready,
    stall, death, restart)."""

    def __init__(self, spec: WorkerSpec, timeout_s: float = 2.0, start_timeout_s: float = 180.0,
                 log: Callable[[str], None] = print, poll_s: float = 0.01, hung_s: float | None = None) -> None:
        if timeout_s <= 0 or start_timeout_s <= 0:
            raise ValueError(f"timeout_s ({timeout_s}) and start_timeout_s ({start_timeout_s}) must be > 0")
        self.spec, self.timeout_s, self.start_timeout_s = spec, timeout_s, start_timeout_s
        self.hung_s = max(10.0 * timeout_s, 10.0) if hung_s is None else hung_s
        self._progress: tuple[float, int] | None = None  # (time, the worker's CPU ticks) of the last progress check
        self.log, self.poll_s = log, poll_s
        self.stats = WorkerStats()
        self.info: dict[str, Any] = {}
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._outbox: queue.Queue[int | None] = queue.Queue()
        self._next_id = 0
        self._proc: Any = None
        self._conn: Any = None
        self._gen = 0
        self._ready = threading.Event()
        self._ready_once = threading.Event()
        self._started_s = 0.0
        self._backoff_s = 0.0
        self._restart_at = 0.0
        self._closed = False
        self._fatal: str | None = None
        self._threads: list[threading.Thread] = []

    # --- life cycle ----------------------------------------------------------------------------------------------
    def start(self, wait: bool = True, should_stop: Callable[[], bool] = lambda: False) -> dict[str, Any]:
        """Start the worker and the two threads; with ``wait``, block until it is ready (``should_stop()`` True
        aborts the wait) and return its ready info (pid, cameras, steps)."""
        # the monitor thread spawns every worker: PR_SET_PDEATHSIG fires when the *thread* that started the child
        # ends, and the monitor lives as long as this object
        for name, target in (("expert-send", self._send_loop), ("expert-monitor", self._monitor_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        while wait and not self._ready_once.wait(0.05):
            if self._fatal is not None:
                raise ExpertWorkerError(f"the expert worker could not load the policy: {self._fatal}")
            if should_stop():
                raise InterruptedError("stopped while the expert worker was starting")
        return dict(self.info)

    @property
    def pid(self) -> int | None:
        p = self._proc
        return p.pid if p is not None else None

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    def close(self, timeout_s: float = 1.0) -> None:
        self._closed = True
        self._outbox.put(None)
        with self._lock:
            proc, conn = self._proc, self._conn
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.send(None)
        if proc is not None:
            proc.join(timeout_s)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout_s)
        self._fail_all(ExpertWorkerError("the expert worker was closed"))

    # --- jobs ------------------------------------------------------------------------------------------------------
    def submit(self, job: WorkerJob) -> Future:
        """Queue ``job``; -> a Future of its ExpertResult (latency: submit to answer, ms). Never blocks."""
        fut: Future = Future()
        if self._closed:
            fut.set_exception(ExpertWorkerError("the expert worker is closed"))
            return fut
        if self._fatal is not None:
            fut.set_exception(ExpertWorkerError(f"the expert worker cannot load its policy: {self._fatal}"))
            return fut
        with self._lock:
            jid = self._next_id
            self._next_id += 1
            self._pending[jid] = _Pending(fut, job, time.monotonic())
        self._outbox.put(jid)
        return fut

    # --- internals (the two threads) ----------------------------------------------------------------------------
    def _spawn(self) -> None:
        """Start a new worker process (lock held)."""
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child, self.spec), name="wayvla-expert", daemon=True)
        proc.start()
        child.close()
        self._gen += 1
        self._proc, self._conn = proc, parent
        self._ready.clear()
        self._started_s = time.monotonic()
        self.stats.started += 1
        self._event(f"expert worker pid {proc.pid} starting ({self.spec.checkpoint or 'bundled default'})")

    def _event(self, line: str) -> None:
        self.stats.events.append(line)
        with contextlib.suppress(Exception):
            self.log(line)

    def _send_loop(self) -> None:
        while True:
            jid = self._outbox.get()
            if jid is None or self._closed:
                return
            while not self._ready.wait(0.05):  # a restarting worker: the job waits for the new one
                if self._closed:
                    return
                with self._lock:
                    if jid not in self._pending:
                        break
            with self._lock:
                p = self._pending.get(jid)
                conn, gen = self._conn, self._gen
                if p is None or p.future.done():
                    continue
                p.gen, p.sent_s = gen, time.monotonic()
            try:
                conn.send((jid, p.job))  # may block on a stopped worker: this thread waits, the loop does not
            except (OSError, ValueError, EOFError):
                with self._lock:
                    p.gen = -1  # the worker went away mid-send: the monitor restarts it, the job is sent again
                self._outbox.put(jid)
                time.sleep(self.poll_s)

    def _monitor_loop(self) -> None:
        while not self._closed:
            with self._lock:
                proc, conn, gen = self._proc, self._conn, self._gen
            if proc is None:
                if time.monotonic() >= self._restart_at:
                    with self._lock:
                        self._spawn()
                else:
                    time.sleep(self.poll_s)
                continue
            try:
                has = conn.poll(self.poll_s)
                msg = conn.recv() if has else None
            except (EOFError, OSError):
                msg, has = None, False
                proc.join(0.2)
            if msg is not None:
                self._on_message(msg, gen)
            self._check(proc, gen)

    def _on_message(self, msg: tuple, gen: int) -> None:
        kind = msg[0]
        if kind == "ready":
            self.info = dict(msg[1])
            self._backoff_s = 0.0
            self._ready.set()
            self._ready_once.set()
            self._event(f"expert worker pid {self.info.get('pid')} ready in "
                        f"{time.monotonic() - self._started_s:.1f} s (nice {self.info.get('nice')}; denoising "
                        f"{self.info.get('compiled', 'n/a')})")
            return
        if kind == "fatal":
            self._fatal = str(msg[1])
            self._event(f"expert worker could not load the policy: {self._fatal}")
            self._fail_all(ExpertWorkerError(f"the expert worker cannot load its policy: {self._fatal}"))
            with self._lock:
                self._closed = True
            return
        with self._lock:
            p = self._pending.pop(msg[1], None)
        if p is None or p.future.done():
            return
        if kind == "result":
            self.stats.answered += 1
            rt = 1000.0 * (time.monotonic() - p.submitted_s)
            if len(self.stats.compute_ms) < 100_000:
                self.stats.compute_ms.append(float(msg[3]))
                self.stats.round_trip_ms.append(rt)
            p.future.set_result(ExpertResult(msg[2], rt))
        else:
            self.stats.failures += 1
            p.future.set_exception(ExpertWorkerError(f"the expert failed in its worker: {msg[2]}"))

    def _check(self, proc: Any, gen: int) -> None:
        now = time.monotonic()
        why = None
        if not proc.is_alive():
            self.stats.deaths += 1
            why = f"the expert worker pid {proc.pid} died (exit code {proc.exitcode})"
        elif not self._ready.is_set():
            if now - self._started_s > self.start_timeout_s:
                why = f"the expert worker pid {proc.pid} was not ready after {self.start_timeout_s:.0f} s"
        else:
            with self._lock:
                late = [p for p in self._pending.values() if p.gen == gen and now - p.sent_s > self.timeout_s]
            wait = now - min(p.sent_s for p in late) if late else 0.0
            stuck = self._stuck(proc.pid, now) if late else None
            if late and (stuck is not None or wait > self.hung_s):
                self.stats.stalls += 1
                why = (f"the expert worker pid {proc.pid} stalled: no answer {wait:.1f} s after a job "
                       + (f"({stuck}; limit {self.timeout_s:.1f} s)" if stuck else f"(limit {self.hung_s:.0f} s)"))
        if why is None:
            return
        if proc.is_alive():
            proc.kill()  # SIGKILL ends a stopped process too
            proc.join(1.0)
        with contextlib.suppress(Exception):
            self._conn.close()
        early = not self._ready.is_set()
        self._backoff_s = min(10.0, max(1.0, 2 * self._backoff_s)) if early else 0.0
        self._event(f"{why}; restarting it" + (f" in {self._backoff_s:.0f} s" if self._backoff_s else ""))
        with self._lock:
            self._proc = self._conn = None
            self._ready.clear()
            self._restart_at = now + self._backoff_s
            stale = [(jid, p) for jid, p in self._pending.items() if p.gen == gen]
            for jid, _ in stale:
                del self._pending[jid]
        for _, p in stale:  # the job it held is lost: the controller holds and replans
            if not p.future.done():
                p.future.set_exception(ExpertWorkerError(f"{why}; it is being restarted"))

    def _stuck(self, pid: int, now: float) -> str | None:
        """Why the worker makes no progress (stopped, or no CPU time for ``timeout_s``), or None if it computes.
        Without /proc (not Linux) a late answer is a stall."""
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return "no /proc to tell slow from stuck"
        state, cpu = fields[0], int(fields[11]) + int(fields[12])  # utime + stime, clock ticks
        if state in ("T", "t"):
            return "stopped"
        mark = self._progress
        if mark is None or mark[1] != cpu:
            self._progress = (now, cpu)  # it used CPU since the last look: computing, if slowly
            return None
        return f"no CPU time for {now - mark[0]:.1f} s" if now - mark[0] > self.timeout_s else None

    def _fail_all(self, err: Exception) -> None:
        with self._lock:
            items = list(self._pending.values())
            self._pending.clear()
        for p in items:
            if not p.future.done():
                p.future.set_exception(err)


# --- the control process's priority ------------------------------------------------------------------------------
def raise_priority(nice: int = -5, rt_priority: int = 0) -> str:
    """Give the calling thread (and the threads it starts later) a higher priority where the OS allows it:
    SCHED_FIFO at ``rt_priority`` (1..99; 0 = not tried), else the niceness ``nice`` (< 0 needs CAP_SYS_NICE).
    -> what was set, for the log."""
    if rt_priority > 0 and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            return f"SCHED_FIFO priority {rt_priority}"
        except (OSError, PermissionError) as e:
            rt_err = f"SCHED_FIFO refused ({e.strerror or e}); "
    else:
        rt_err = ""
    if nice:
        try:
            before = os.getpriority(os.PRIO_PROCESS, 0)
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            return rt_err + f"nice {nice} (was {before})"
        except (OSError, PermissionError) as e:
            return rt_err + f"nice {nice} refused ({e.strerror or e}); priority unchanged"
    return rt_err + "priority unchanged"
