"""Network ground truth from ``relay/events``: delays, fates, the true round trip, estimators.

Every packet through the relay (or the simulator's links) has one :class:`~hil.messages.RelayEvent`
per delivered copy, or one saying it was dropped. From those:

* **delays** per direction: the *applied* delay of each delivered copy, ``t_out - t_in`` (what
  the packet really spent in the emulator; on a HIL run this includes the relay's scheduling
  lateness, and ``t_out`` is stored as a float, so HIL delays carry a rounding of a few
  hundred ns), the *assigned* delay ``delay_ns`` the profile drew, and the lateness between
  them;
* **fates**: packets, dropped, duplicated copies, corrupted copies, packets never delivered
  intact, sequence numbers the relay never saw, and **reordered** deliveries: copies that, in
  delivery order (``t_out``, ties in send order), arrive after a copy with a higher sequence
  number and are therefore discarded by the newest-sample-wins receiver (a copy with the same
  number as the newest is a *duplicate delivery* instead);
* the **true round trip** of what the master shows at each tick: the master holds slave sample
  ``j`` (``rx_seq`` in its telemetry), which echoes master sample ``i`` (the slave's
  ``rx_seq`` at its tick ``j``), so ``T = d_s2m(j) + d_m2s(i)`` with ``d`` the applied delay of
  the first intact copy of each (exactly the simulator's ``oracle``);
* the **delay estimators** recorded in the master telemetry against that truth.

Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.analysis.formatting import ms, num

DIRECTIONS = ("m2s", "s2m")
ESTIMATORS = ("delay_used", "delay_echo", "delay_fir", "delay_fixed", "delay_oracle")


def stats(x: np.ndarray) -> dict[str, float]:
    """``count, mean, std, p50, p99, min, max`` of the finite values of ``x`` (NaN when empty)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {
            "count": 0,
            "mean": math.nan,
            "std": math.nan,
            "p50": math.nan,
            "p99": math.nan,
            "min": math.nan,
            "max": math.nan,
        }
    p50, p99 = np.percentile(x, [50, 99])
    return {
        "count": int(x.size),
        "mean": float(x.mean()),
        "std": float(x.std()),
        "p50": float(p50),
        "p99": float(p99),
        "min": float(x.min()),
        "max": float(x.max()),
    }


@dataclass
class Direction:
    """The events of one direction as arrays (``t_in``, ``t_out`` in s of the scenario clock)."""

    name: str
    seq: np.ndarray
    t_in: np.ndarray
    t_out: np.ndarray  # NaN when dropped
    delay: np.ndarray  # applied, s (NaN when dropped)
    assigned: np.ndarray  # s
    dropped: np.ndarray
    corrupted: np.ndarray
    copy: np.ndarray

    @property
    def delivered(self) -> np.ndarray:
        return ~self.dropped & np.isfinite(self.t_out)

    @property
    def intact(self) -> np.ndarray:
        return self.delivered & ~self.corrupted


def directions(events: dict[str, np.ndarray], t0_ns: int) -> dict[str, Direction]:
    """Split relay events by direction (file order is kept: the send order)."""
    out: dict[str, Direction] = {}
    d = events["direction"]
    t_in_ns = np.asarray(events["t_in_ns"], dtype=np.int64)
    t_out_ns = np.asarray(events["t_out_ns"], dtype=float)  # optional int: NaN when dropped
    for name in DIRECTIONS:
        sel = d == name
        tin = t_in_ns[sel]
        tout = t_out_ns[sel]
        applied = tout - tin.astype(float)  # float: HIL stamps (~1.8e18 ns) round to 256 ns
        out[name] = Direction(
            name=name,
            seq=np.asarray(events["seq"], dtype=np.int64)[sel],
            t_in=(tin - t0_ns) * 1e-9,
            t_out=(tout - float(t0_ns)) * 1e-9,
            delay=applied * 1e-9,
            assigned=np.asarray(events["delay_ns"], dtype=float)[sel] * 1e-9,
            dropped=np.asarray(events["dropped"], dtype=bool)[sel],
            corrupted=np.asarray(events["corrupted"], dtype=bool)[sel],
            copy=np.asarray(events["copy"], dtype=np.int64)[sel],
        )
    return out


def nunique(x: np.ndarray) -> int:
    """Number of distinct values (sort-based: faster than ``np.unique``'s hashing on ints)."""
    if x.size == 0:
        return 0
    s = np.sort(x, kind="stable")
    return int(1 + np.count_nonzero(s[1:] != s[:-1]))


def delivery_order_counts(seq: np.ndarray, t_out: np.ndarray) -> tuple[int, int]:
    """``(reordered, duplicate)`` deliveries of intact copies in delivery order.

    ``seq``/``t_out`` are in send order; a stable sort on ``t_out`` keeps send order for ties,
    as the simulator's delivery queue does. A delivery is *reordered* when its sequence number
    is below the highest delivered before it, a *duplicate* when equal to it.
    """
    if seq.size == 0:
        return 0, 0
    order = np.argsort(t_out, kind="stable")
    s = seq[order]
    prev = np.empty_like(s)
    prev[0] = -1
    np.maximum.accumulate(s[:-1], out=prev[1:])
    return int(np.count_nonzero(s < prev)), int(np.count_nonzero(s == prev))


def first_delivery(d: Direction) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique sequence numbers with an intact delivery, and the applied delay (s) of the
    first intact copy of each (the one the receiver accepts)."""
    ok = d.intact
    seq, t_out, delay = d.seq[ok], d.t_out[ok], d.delay[ok]
    if seq.size == 0:
        return seq, delay
    order = np.lexsort((t_out, seq))
    seq, delay = seq[order], delay[order]
    first = np.r_[True, seq[1:] != seq[:-1]]
    return seq[first], delay[first]


def lookup(keys: np.ndarray, values: np.ndarray, query: np.ndarray, fill: float = math.nan) -> np.ndarray:
    """``values[keys == q]`` for each ``q`` of ``query`` (``keys`` sorted unique), else ``fill``."""
    query = np.asarray(query)
    out = np.full(query.shape, fill, dtype=float if isinstance(fill, float) else values.dtype)
    if keys.size == 0:
        return out
    idx = np.clip(np.searchsorted(keys, query), 0, keys.size - 1)
    hit = keys[idx] == query
    out[hit] = values[idx[hit]]
    return out


def direction_metrics(d: Direction) -> dict[str, Any]:
    """Statistics and fate counts of one direction (see the module notes)."""
    packets = int(np.count_nonzero(d.copy == 0))
    delivered = d.delivered
    intact = d.intact
    reordered, dup_deliveries = delivery_order_counts(d.seq[intact], d.t_out[intact])
    n_intact = nunique(d.seq[intact])
    n_seen = nunique(d.seq)
    span = int(d.seq.max() - d.seq.min() + 1) if d.seq.size else 0
    late = d.delay[delivered] - d.assigned[delivered]
    return {
        "packets": packets,
        "delivered_copies": int(np.count_nonzero(delivered)),
        "dropped": int(np.count_nonzero(d.dropped)),
        "duplicated": int(np.count_nonzero(d.copy > 0)),
        "corrupted": int(np.count_nonzero(d.corrupted & delivered)),
        "reordered": reordered,
        "duplicate_deliveries": dup_deliveries,
        "lost": n_seen - n_intact,
        "unseen_seqs": span - n_seen,
        "loss_rate": float(np.count_nonzero(d.dropped)) / packets if packets else math.nan,
        "delay_s": stats(d.delay[delivered]),
        "assigned_delay_s": stats(d.assigned[delivered]),
        "lateness_s": {k: v for k, v in stats(late).items() if k in ("mean", "p50", "p99", "max")},
    }


def round_trip_truth(
    dirs: dict[str, Direction], master_rx: np.ndarray, slave_seq: np.ndarray, slave_rx: np.ndarray
) -> np.ndarray:
    """True round trip (s) of the data the master holds at each of its ticks (NaN if undefined).

    Parameters
    ----------
    dirs
        From :func:`directions`.
    master_rx
        Master telemetry ``rx_seq``: the slave sample held (-1 before the first).
    slave_seq, slave_rx
        Slave telemetry ``seq`` and ``rx_seq``: which master sample slave sample ``seq`` echoes.
    """
    k_m, d_m = first_delivery(dirs["m2s"])
    k_s, d_s = first_delivery(dirs["s2m"])
    order = np.argsort(slave_seq, kind="stable")
    s_keys, s_rx = np.asarray(slave_seq)[order], np.asarray(slave_rx, dtype=float)[order]
    if s_keys.size > 1:
        keep = np.r_[s_keys[1:] != s_keys[:-1], True]  # a restarted node: keep the last
        s_keys, s_rx = s_keys[keep], s_rx[keep]
    master_rx = np.asarray(master_rx, dtype=np.int64)
    echo = lookup(s_keys, s_rx, master_rx, fill=-1.0)
    d_back = lookup(k_s, d_s, master_rx)
    d_fwd = lookup(k_m, d_m, echo.astype(np.int64))
    truth = d_back + d_fwd
    truth[(master_rx < 0) | (echo < 0)] = math.nan
    return truth


def estimator_metrics(master: dict[str, np.ndarray], truth: np.ndarray) -> dict[str, Any]:
    """Bias, RMS and p99 of ``|error|`` of each recorded estimator against ``truth`` (s)."""
    out: dict[str, Any] = {}
    for name in ESTIMATORS:
        if name not in master:
            continue
        est = np.asarray(master[name], dtype=float)
        both = np.isfinite(est) & np.isfinite(truth)
        err = est[both] - truth[both]
        n = int(err.size)
        out[name.removeprefix("delay_")] = {
            "count": n,
            "coverage": n / truth.size if truth.size else math.nan,
            "bias_s": float(err.mean()) if n else math.nan,
            "rms_s": float(np.sqrt(np.mean(err * err))) if n else math.nan,
            "p99_abs_s": float(np.percentile(np.abs(err), 99)) if n else math.nan,
            "max_abs_s": float(np.max(np.abs(err))) if n else math.nan,
            "mean_s": float(est[both].mean()) if n else math.nan,
        }
    return out


def stale_transitions(stale: np.ndarray) -> int:
    """Fresh-to-stale transitions of a receiver's ``stale`` flag (the initial wait is not one)."""
    s = np.asarray(stale, dtype=bool)
    return int(np.count_nonzero(~s[:-1] & s[1:])) if s.size > 1 else 0


def last_rx(timing: dict[str, np.ndarray] | None) -> dict[str, int] | None:
    """The last receiver counters published on a node's timing channel (cumulative)."""
    if timing is None or "rx" not in timing:
        return None
    for item in timing["rx"][::-1]:
        if item is None:
            continue
        if isinstance(item, dict):
            return {k: int(v) for k, v in item.items() if isinstance(v, int | float)}
        fields = getattr(item, "__struct_fields__", ())
        return {k: int(getattr(item, k)) for k in fields}
    return None


def receiver_metrics(
    tel: dict[str, np.ndarray] | None, timing: dict[str, np.ndarray] | None, dt: float | None
) -> dict[str, Any]:
    """Stale events at one receiver: from its telemetry flag and, on HIL runs, its own counters."""
    out: dict[str, Any] = {}
    if tel is not None and "stale" in tel:
        stale = np.asarray(tel["stale"], dtype=bool)
        fresh = np.flatnonzero(~stale)
        after = stale[fresh[0] :] if fresh.size else stale[:0]
        out["stale_events"] = stale_transitions(stale)
        out["stale_ticks"] = int(np.count_nonzero(after))
        out["stale_time_s"] = float(np.count_nonzero(after) * dt) if dt else math.nan
        out["first_fresh_tick"] = int(fresh[0]) if fresh.size else None
    rx = last_rx(timing)
    if rx is not None:
        out["counters"] = rx
    return out


def network_metrics(events: dict[str, np.ndarray], t0_ns: int) -> tuple[dict[str, Any], dict[str, Direction]]:
    """Per-direction metrics of :func:`direction_metrics` and the split events."""
    dirs = directions(events, t0_ns)
    return {name: direction_metrics(d) for name, d in dirs.items()}, dirs


def ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic ``sup |F_a - F_b|`` of the empirical CDFs."""
    a, b = np.sort(a), np.sort(b)
    grid = np.concatenate([a, b])
    fa = np.searchsorted(a, grid, side="right") / a.size
    fb = np.searchsorted(b, grid, side="right") / b.size
    return float(np.max(np.abs(fa - fb)))


def profile_comparison(
    scen: Any,
    dirs: dict[str, Direction],
    net: dict[str, Any],
    max_samples: int = 50_000,
) -> dict[str, np.ndarray]:
    """An independent draw of each profile's delays (NetemSampler), compared with the run's."""
    if scen is None:
        return {}
    from hil.netem import NetemSampler

    out: dict[str, np.ndarray] = {}
    for i, (name, profile) in enumerate((("m2s", scen.forward), ("s2m", scen.backward))):
        d = dirs[name]
        n = int(min(max(np.count_nonzero(d.copy == 0), 1000), max_samples))
        seed = profile.seed if profile.seed is not None else scen.spec.seed + i
        sampler = NetemSampler(profile, seed=seed + 1_000_003, t0_ns=0)
        step = round(1e9 / scen.spec.rate)
        draws = []
        for k in range(n):
            fate = sampler.send(k * step, 64)
            draws.extend(delay for _c, delay, _bad in fate.deliveries)
        x = np.asarray(draws, dtype=float) * 1e-9
        out[name] = x
        rec = d.delay[d.delivered]
        comp = {
            "samples": int(x.size),
            "seed": sampler.seed,
            **{k: v for k, v in stats(x).items() if k in ("mean", "std", "p50", "p99")},
        }
        if x.size and rec.size:
            comp["ks_distance"] = ks_distance(rec, x)
        net[name]["profile"] = comp
    return out


def report_blocks(m: dict[str, Any]) -> list[tuple]:
    net = m.get("network") or {}
    out: list[tuple] = [("h2", "Network and delay estimation")]
    if not net.get("available"):
        return [*out, ("p", "No relay events.")]
    rows = []
    for key, label in (
        ("packets", "packets"),
        ("dropped", "dropped"),
        ("duplicated", "duplicated copies"),
        ("corrupted", "corrupted copies"),
        ("reordered", "reordered deliveries"),
        ("lost", "never delivered intact"),
        ("unseen_seqs", "sequence numbers never seen"),
    ):
        rows.append([label, *(num(net[d][key]) for d in ("m2s", "s2m"))])
    for key in ("mean", "std", "p50", "p99", "min", "max"):
        rows.append([f"delay {key}", *(ms(net[d]["delay_s"][key]) for d in ("m2s", "s2m"))])
    rows.append(["relay lateness p99", *(ms(net[d]["lateness_s"]["p99"]) for d in ("m2s", "s2m"))])
    if "profile" in net["m2s"]:
        rows.append(
            [
                "profile draw mean / std",
                *(f"{ms(net[d]['profile']['mean'])} / {ms(net[d]['profile']['std'])}" for d in ("m2s", "s2m")),
            ]
        )
        rows.append(
            [
                "KS distance to the profile",
                *(num(net[d]["profile"].get("ks_distance"), 3) for d in ("m2s", "s2m")),
            ]
        )
    out.append(("figure", "delay_trace.png", [("table", ["", "m2s (forward)", "s2m (backward)"], rows)]))
    out.append(("figure", "delay_histogram.png", []))
    rx = net.get("receivers") or {}
    rrows = []
    for site, d in rx.items():
        c = d.get("counters") or {}
        rrows.append(
            [
                site,
                num(d.get("stale_events")),
                num(d.get("stale_time_s"), unit="s"),
                num(c.get("reordered")),
                num(c.get("duplicate")),
                num(c.get("malformed")),
                num(c.get("stale_events")),
            ]
        )
    out.append(
        (
            "table",
            [
                "receiver",
                "stale events (telemetry)",
                "stale time",
                "reordered (node)",
                "duplicate (node)",
                "malformed (node)",
                "stale events (node)",
            ],
            rrows,
        )
    )
    est = m.get("delay_estimation") or {}
    if est.get("available"):
        table = ("table", ["estimator", "bias", "RMS", "p99 |error|", "max |error|", "coverage"],
                 estimator_rows(est))
        out.append(("figure", "estimators.png", [table]))
    return out


_ERRORS = ("bias_s", "rms_s", "p99_abs_s", "max_abs_s", "coverage")


def estimator_rows(est: dict[str, Any]) -> list[list[str]]:
    """The estimator table's rows: one per estimator with values, the one in use marked.

    The ``used`` entry (the delay the controller used) gets no row of its own when it is the
    named estimator's to the last digit, and an estimator the recording has no value of (the
    simulator's oracle in a HIL run) none at all; the metrics keep both.
    """
    named = est["estimators"]
    used = est.get("used")
    rows = []
    for name, e in named.items():
        if e.get("count", 1) == 0:  # no value: its errors are all NaN
            continue
        if name == "used" and used in named and all(e.get(k) == named[used].get(k) for k in _ERRORS):
            continue
        rows.append([name + (" (used)" if name == used else ""), ms(e["bias_s"]), ms(e["rms_s"]),
                     ms(e["p99_abs_s"]), ms(e["max_abs_s"]), num(e["coverage"], 3)])
    return rows
