"""Soft real-time loops: fixed rate on absolute deadlines, measured timing.

A loop never sleeps ``period`` after its work (that drifts by the work's duration); it sleeps
until the next absolute deadline ``t0 + k * period`` on the monotonic clock, with a short spin
before the deadline for precision. A tick that starts after its deadline has passed is an
*overrun*: it is counted, and the loop still executes every tick (each tick is one controller
sample; skipping would silently change the discrete-time controller), catching up as fast as it
can; only when it falls more than ``max_lag`` behind does it re-anchor its schedule, which is
counted too (``resyncs``).

:func:`tune_process` tries SCHED_FIFO and a CPU affinity and tunes the garbage collector; when
the process is not permitted to use SCHED_FIFO it says so once and goes on.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.messages import DeviceStats, LoopTiming, ReceiverStats

log = logging.getLogger(__name__)

# Sleep until this close to the deadline, then spin. Spinning costs CPU at SCHED_FIFO that the
# other processes of the stack (router, relay, recorder) need on a 2-core machine, so it is off by
# default; with a 1 us timer slack a plain sleep wakes within tens of microseconds when idle.
SPIN_NS = 0


def tune_process(*, realtime: bool = True, priority: int = 50, cpu: int | None = None) -> str:
    """Apply real-time settings where permitted; returns a short description of what was applied."""
    applied = []
    try:  # timer slack 1 us (default 50 us) makes sleeps wake closer to their deadline
        import ctypes

        if ctypes.CDLL(None).prctl(29, 1000, 0, 0, 0) == 0:  # PR_SET_TIMERSLACK
            applied.append("timerslack 1us")
    except (OSError, AttributeError):
        pass
    if realtime and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            applied.append(f"SCHED_FIFO {priority}")
        except (PermissionError, OSError) as exc:
            log.warning("SCHED_FIFO not permitted (%s); running with the normal scheduler "
                        "(grant CAP_SYS_NICE or an rtprio limit for better timing)", exc.strerror or exc)
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
            applied.append(f"cpu {cpu}")
        except (PermissionError, OSError, ValueError) as exc:
            log.warning("CPU affinity %s not applied: %s", cpu, exc)
    # fewer, later collections of the young generation: the loop allocates small short-lived
    # objects; a full collection of everything allocated at start-up is done once and frozen
    gc.collect()
    if hasattr(gc, "freeze"):
        gc.freeze()
    gc.set_threshold(50_000, 50, 100)
    applied.append("gc tuned")
    return ", ".join(applied) if applied else "none"


@dataclass
class TimingWindow:
    """Loop statistics accumulated between two :meth:`RateLoop.timing` reports."""

    periods: list[int]
    lateness: list[int]
    compute: list[int]


class RateLoop:
    """Run ``body(tick, t_ns)`` at ``rate`` Hz on absolute deadlines until ``stop()`` returns True.

    Parameters
    ----------
    rate
        Loop rate in Hz.
    name
        Node name reported in :class:`~hil.messages.LoopTiming`.
    max_lag
        Seconds behind schedule after which the schedule is re-anchored instead of catching up.
    clock
        Monotonic clock in ns (injectable for tests).
    align
        Put the deadlines on whole multiples of the period of ``clock`` (``CLOCK_MONOTONIC`` is
        one clock for every process of a host), so that loops of the same rate in different
        processes tick together: the master's and the slave's samples then reach the relay in
        the same moment, and the stack wakes fewer times per tick.
    """

    def __init__(self, rate: float, name: str, *, max_lag: float = 0.5,
                 clock: Callable[[], int] = time.monotonic_ns, realtime_note: str = "none", spin_ns: int = SPIN_NS,
                 align: bool = False):
        self.align = align
        self.rate = float(rate)
        self.period_ns = round(1e9 / rate)
        self.name = name
        self.max_lag_ns = int(max_lag * 1e9)
        self.clock = clock
        self.realtime = realtime_note
        self.spin_ns = int(spin_ns)
        self.ticks = 0
        self.overruns = 0
        self.resyncs = 0
        self._overruns_reported = 0
        self._window = TimingWindow([], [], [])
        self._last_start: int | None = None

    def _sleep_until(self, deadline: int) -> None:
        clock = self.clock
        remaining = deadline - clock()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        while clock() < deadline:
            pass

    def run(self, body: Callable[[int, int], None], stop: Callable[[], bool]) -> None:
        """Execute ticks until ``stop()``; ``body`` gets the tick number and its deadline (monotonic ns)."""
        clock = self.clock
        period = self.period_ns
        t0 = clock()
        if self.align:
            t0 = -(-t0 // period) * period
        k = 0
        win = self._window
        while not stop():
            deadline = t0 + k * period
            now = clock()
            if now < deadline:
                self._sleep_until(deadline)
                start = clock()
            else:
                start = now
                if now - deadline > period // 2:
                    self.overruns += 1
                if now - deadline > self.max_lag_ns:
                    self.resyncs += 1
                    t0 = now - k * period
                    deadline = now
            if self._last_start is not None:
                win.periods.append(start - self._last_start)
            win.lateness.append(start - deadline)
            self._last_start = start
            body(k, deadline)
            win.compute.append(clock() - start)
            k += 1
            self.ticks = k

    def record_tick(self, start: int, deadline: int, end: int, *, overrun_ns: int | None = None) -> None:
        """Account one tick executed at ``start`` for ``deadline`` (ending at ``end``) by a driver
        other than :meth:`run` (an event-driven loop); late by more than ``overrun_ns`` (default
        half a period) is an overrun."""
        win = self._window
        if self._last_start is not None:
            win.periods.append(start - self._last_start)
        win.lateness.append(start - deadline)
        win.compute.append(end - start)
        self._last_start = start
        if start - deadline > (self.period_ns // 2 if overrun_ns is None else overrun_ns):
            self.overruns += 1
        self.ticks += 1

    def timing(self, stamp_ns: int, rx: ReceiverStats | None = None, device: DeviceStats | None = None) -> LoopTiming:
        """Statistics since the previous call (and cumulative counters), then reset the window.

        Call it from the loop's own thread (from ``body``) or after :meth:`run` returned.
        """
        win = self._window
        per = np.asarray(win.periods, dtype=float) if win.periods else np.asarray([float(self.period_ns)])
        late = np.asarray(win.lateness, dtype=float) if win.lateness else np.zeros(1)
        comp = np.asarray(win.compute, dtype=float) if win.compute else np.zeros(1)
        n_window = len(win.lateness)
        for series in (win.periods, win.lateness, win.compute):  # run() holds these very lists
            series.clear()
        new_overruns = self.overruns - self._overruns_reported
        self._overruns_reported = self.overruns
        return LoopTiming(
            stamp_ns=stamp_ns,
            node=self.name,
            rate_hz=self.rate,
            ticks=self.ticks,
            window_ticks=n_window,
            period_mean_ns=float(per.mean()),
            period_p50_ns=float(np.percentile(per, 50)),
            period_p99_ns=float(np.percentile(per, 99)),
            period_max_ns=float(per.max()),
            lateness_p99_ns=float(np.percentile(late, 99)),
            overruns=self.overruns,
            overruns_window=new_overruns,
            compute_p99_ns=float(np.percentile(comp, 99)),
            realtime=self.realtime,
            rx=rx,
            device=device,
        )


class _ProbeState:
    __slots__ = ("x", "v")


def python_speed_ns(iterations: int = 20_000, repeat: int = 5) -> float:
    """Nanoseconds per iteration of a small interpreted loop (attribute and float arithmetic),
    the best of ``repeat`` runs (about 50 ms in all on a slow host).

    The stack's per-tick cost is interpreted Python and syscalls; this is the part that differs
    most between hosts with the same CPU count (the build machine measured 265-290 ns on a day
    when it ran the simulator benchmark at half its usual speed, see BENCHMARKS.md).
    """
    best = float("inf")
    for _ in range(repeat):
        s = _ProbeState()
        s.x = s.v = 0.0
        acc = 0.0
        start = time.perf_counter_ns()
        for _ in range(iterations):
            s.v += 0.001 * (1.0 - s.x) - 0.0001 * s.v
            s.x += 0.001 * s.v
            acc += abs(s.x)
        best = min(best, time.perf_counter_ns() - start)
    return best / iterations
