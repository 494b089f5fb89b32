"""Network profiles: one YAML file per direction, with ``tc netem`` vocabulary and semantics.

A profile describes what one direction of a link does to each packet: delay (mean, jitter,
correlation, distribution), loss (random, Gilbert-Elliott, or netem's 4-state model),
duplication, corruption, reordering, a serialisation rate and a queue limit, as netem does;
plus what netem cannot do: a time-varying ``schedule``, a sinusoidal ``wander`` of the delay
mean, and replay of a recorded delay ``trace``. The format is described in ``docs/profiles.md``.

Files are validated strictly (unknown keys are errors) and every error names the file and the
field, with what was expected and what was found.
"""

from __future__ import annotations

import copy
import csv
import math
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import msgspec

from hil import data as _data
from hil.config import MAX_SECONDS, BitRate, Percent, Seconds, convert, load_yaml
from hil.errors import ConfigError

__all__ = [
    "PROFILE_DIR", "CorruptSpec", "DelaySpec", "DuplicateSpec", "GilbertElliottLoss", "LossSpec",
    "NetemProfile", "RandomLoss", "RateSpec", "ReorderSpec", "SchedulePoint", "StateLoss",
    "TraceData", "TraceSpec", "WanderSpec", "load_profile", "profile_from_mapping",
    "profile_to_mapping", "read_trace", "resolve_profile_path",
]

#: Directory of the profiles shipped with the project (``hil/data/netem_profiles``, which a clone
#: also has as ``netem_profiles/``; see :mod:`hil.data`).
PROFILE_DIR = _data.PROFILE_DIR

Distribution = Literal["uniform", "normal", "pareto", "paretonormal"]
TimeUnit = Literal["s", "ms", "us", "ns"]
_UNIT_NS = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}
_MAX_TRACE_NS = MAX_SECONDS * 1e9  # as for durations in files: times stay far from 64-bit limits
_ZERO_S = Seconds(0.0)
_ZERO_P = Percent(0.0)


class _Spec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Base of the profile sections: unknown keys are errors."""


class DelaySpec(_Spec):
    """netem ``delay MEAN JITTER CORRELATION distribution DIST``.

    Without a table (``uniform``) the delay is uniform in ``[mean - jitter, mean + jitter)``;
    with a table it is ``mean + jitter * table value`` (netem's tables are scaled so that the
    normal one has unit standard deviation). Delays below zero are sent at once (zero delay).
    """

    mean: Seconds = _ZERO_S
    jitter: Seconds = _ZERO_S
    correlation: Percent = _ZERO_P
    distribution: Distribution = "uniform"


class RandomLoss(_Spec, tag_field="model", tag="random"):
    """netem ``loss random PERCENT [CORRELATION]`` (independent, or netem-correlated, loss)."""

    percent: Percent = _ZERO_P
    correlation: Percent = _ZERO_P


class GilbertElliottLoss(_Spec, tag_field="model", tag="gilbert_elliott"):
    """netem ``loss gemodel P [R [1-H [1-K]]]``: a two-state Markov chain.

    ``p`` is the good-to-bad and ``r`` the bad-to-good transition probability per packet,
    ``one_minus_h`` the loss probability in the bad state and ``one_minus_k`` in the good
    state. tc's defaults: ``r = 100 % - p``, ``1-h = 100 %``, ``1-k = 0 %``.
    """

    p: Percent
    r: Percent | None = None
    one_minus_h: Percent = Percent(100.0)
    one_minus_k: Percent = _ZERO_P


class StateLoss(_Spec, tag_field="model", tag="state"):
    """netem ``loss state P13 [P31 [P32 [P23 [P14]]]]``: the 4-state GI model of Salsano et al.

    States: 1 received in a gap, 2 received in a burst, 3 lost in a burst, 4 isolated loss.
    tc's defaults: ``p31 = 100 % - p13``, ``p32 = 0``, ``p23 = 100 %``, ``p14 = 0``.
    """

    p13: Percent
    p31: Percent | None = None
    p32: Percent = _ZERO_P
    p23: Percent = Percent(100.0)
    p14: Percent = _ZERO_P


LossSpec = RandomLoss | GilbertElliottLoss | StateLoss
_LOSS_MODELS = ("random", "gilbert_elliott", "state")


class DuplicateSpec(_Spec):
    """netem ``duplicate PERCENT [CORRELATION]``."""

    percent: Percent = _ZERO_P
    correlation: Percent = _ZERO_P


class CorruptSpec(_Spec):
    """netem ``corrupt PERCENT [CORRELATION]`` (one bit flipped in the copy)."""

    percent: Percent = _ZERO_P
    correlation: Percent = _ZERO_P


class ReorderSpec(_Spec):
    """netem ``reorder PERCENT [CORRELATION] [gap DISTANCE]``.

    After ``gap - 1`` normally delayed packets, each packet is sent at once (no delay) with
    probability ``percent``; sending one at once restarts the count. tc's default gap is 1
    (every packet is a candidate). Needs a delay, as in tc.
    """

    percent: Percent = _ZERO_P
    correlation: Percent = _ZERO_P
    gap: Annotated[int, msgspec.Meta(ge=1, le=2**32 - 1)] = 1


class RateSpec(_Spec):
    """netem ``rate RATE [PACKETOVERHEAD [CELLSIZE [CELLOVERHEAD]]]``: serialisation, FIFO."""

    rate: BitRate
    packet_overhead: Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)] = 0
    cell_size: Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)] = 0
    cell_overhead: Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)] = 0


class WanderSpec(_Spec):
    """Beyond netem: ``amplitude * sin(2 pi t / period + phase)`` added to the delay mean."""

    amplitude: Seconds
    period: Seconds
    phase: float = 0.0


class TraceSpec(_Spec):
    """Beyond netem: replay of a recorded one-way delay trace (CSV with a header row).

    The trace's first row is at the sampler's time zero. The delay column replaces
    ``delay.mean`` (jitter, distribution and correlation still apply on top); an optional loss
    column is a loss probability in [0, 1] (0/1 for a recorded indicator), held from its row
    to the next one.
    """

    file: Path
    time_column: str = "time"
    delay_column: str = "delay"
    loss_column: str | None = None
    time_unit: TimeUnit = "s"
    delay_unit: TimeUnit = "ms"
    loop: bool = False
    interpolation: Literal["linear", "previous"] = "linear"


class SchedulePoint(_Spec):
    """Beyond netem: from ``at`` on, these settings replace the base profile's.

    Sections a point leaves out are the base profile's; a mapping section is merged key by
    key over the base section (a loss section with another ``model`` replaces it); ``null``
    turns a section off. With ``ramp: linear`` the delay mean moves linearly from the value
    in force at the previous point (or at time zero) to this point's mean, reached at ``at``.
    """

    at: Seconds
    ramp: Literal["step", "linear"] = "step"
    delay: DelaySpec = msgspec.field(default_factory=DelaySpec)
    loss: LossSpec | None = None
    duplicate: DuplicateSpec | None = None
    corrupt: CorruptSpec | None = None
    reorder: ReorderSpec | None = None
    rate: RateSpec | None = None


class NetemProfile(_Spec):
    """One direction of a link: netem's settings plus schedule, wander and trace.

    ``correlation_model`` picks how ``correlation`` values act: ``netem`` reproduces the
    kernel's arithmetic exactly, ``ar1`` is a Gaussian-copula AR(1) process that keeps the
    marginal distribution and loss rate (see ``docs/profiles.md``). ``seed`` makes the sampler
    deterministic; without one it is derived from ``name``.
    """

    name: str = ""
    description: str = ""
    delay: DelaySpec = msgspec.field(default_factory=DelaySpec)
    loss: LossSpec | None = None
    duplicate: DuplicateSpec | None = None
    corrupt: CorruptSpec | None = None
    reorder: ReorderSpec | None = None
    rate: RateSpec | None = None
    limit: Annotated[int, msgspec.Meta(ge=1, le=2**32 - 1)] | None = None
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)] | None = None
    correlation_model: Literal["netem", "ar1"] = "netem"
    wander: WanderSpec | None = None
    schedule: list[SchedulePoint] = []
    trace: TraceSpec | None = None


_SECTIONS = ("delay", "loss", "duplicate", "corrupt", "reorder", "rate")


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def resolve_profile_path(ref: str | Path, relative_to: Path | None = None, *, option: str | None = None) -> Path:
    """Find the profile file a reference names.

    Parameters
    ----------
    ref
        An absolute path; a path relative to ``relative_to``; or a bare name such as ``lan``
        (``.yaml`` may be left out), which also resolves to the shipped ``lan.yaml``
        (:data:`PROFILE_DIR`). A relative path through the shipped folder's name
        (``netem_profiles/lan.yaml``, ``../netem_profiles/lan.yaml``) that does not exist
        resolves to the shipped file too.
    relative_to
        The referencing file (its directory is used) or a directory; the current directory
        when ``None``.
    option
        The command-line argument the reference came from (``--forward``, ``profile``), named
        in the error.

    Returns
    -------
    Path
        The first candidate that exists.

    Raises
    ------
    ConfigError
        When no candidate exists; the message lists the paths tried.
    """
    ref_path = Path(ref).expanduser()
    if relative_to is None:
        base = Path.cwd()
    else:
        base = Path(relative_to)
        base = base if base.is_dir() else base.parent
    candidates = [ref_path] if ref_path.is_absolute() else [base / ref_path]
    if not ref_path.suffix:
        candidates.append(candidates[0].with_name(candidates[0].name + ".yaml"))
    candidates += _data.shipped_candidates(ref_path, "netem_profiles")
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    tried = ", ".join(str(c) for c in dict.fromkeys(candidates))
    raise ConfigError(f"expected a profile file or a profile name, found {str(ref)!r} "
                      f"(tried {tried})", file=str(relative_to) if relative_to else None, option=option)


def load_profile(path: str | Path) -> NetemProfile:
    """Read, validate and return the profile in ``path`` (see :func:`profile_from_mapping`)."""
    path = Path(path)
    raw = load_yaml(path)
    return profile_from_mapping(raw, file=path, default_name=path.stem)


def profile_from_mapping(data: Any, *, file: str | Path | None = None,
                         default_name: str | None = None) -> NetemProfile:
    """Validate a raw mapping (parsed YAML, possibly with overrides applied) as a profile.

    Parameters
    ----------
    data
        The parsed mapping.
    file
        The file it came from: named in errors, and the base of a relative ``trace.file``.
    default_name
        ``name`` when the mapping has none (``load_profile`` uses the file's stem).

    Returns
    -------
    NetemProfile
        With every default made explicit (tc's ``gemodel``/``state`` defaults, merged schedule
        points, an absolute trace path).
    """
    fname = str(file) if file is not None else None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"expected a mapping of profile fields, found {type(data).__name__}",
                          file=fname)
    raw = _normalise(copy.deepcopy(data), fname)
    profile = convert(raw, NetemProfile, file=fname)
    if not profile.name:
        profile.name = default_name or (Path(fname).stem if fname else "inline")
    _fill_defaults(profile)
    if profile.trace is not None and not profile.trace.file.is_absolute():
        base = Path(fname).resolve().parent if fname else Path.cwd()
        profile.trace.file = base / profile.trace.file
    _check(profile, fname)
    return profile


def profile_to_mapping(profile: NetemProfile) -> dict[str, Any]:
    """Plain data of a profile (seconds, percent, bit/s), loadable again by
    :func:`profile_from_mapping`."""
    return msgspec.to_builtins(profile, enc_hook=_enc_hook)


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, float):
        return float(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _normalise_loss(loss: Any, field: str, file: str | None) -> Any:
    """``loss: 1%`` and a mapping without ``model`` mean netem's random loss."""
    if loss is None:
        return None
    if isinstance(loss, int | float | str) and not isinstance(loss, bool):
        return {"model": "random", "percent": loss}
    if isinstance(loss, dict):
        model = loss.setdefault("model", "random")
        if model not in _LOSS_MODELS:
            raise ConfigError(f"expected one of {', '.join(_LOSS_MODELS)}, found {model!r}",
                              file=file, field=f"{field}.model")
    return loss


def _normalise_delay(delay: Any) -> Any:
    """``delay: 150ms`` means ``delay: {mean: 150ms}``."""
    if isinstance(delay, int | float | str) and not isinstance(delay, bool):
        return {"mean": delay}
    return delay


def _merge(base: Any, over: Any, section: str) -> Any:
    if over is None or not isinstance(over, dict) or not isinstance(base, dict):
        return copy.deepcopy(over)
    if section == "loss" and over.get("model", base.get("model")) != base.get("model"):
        return copy.deepcopy(over)
    merged = copy.deepcopy(base)
    merged.update(copy.deepcopy(over))
    return merged


def _normalise(raw: dict[str, Any] | None, file: str | None) -> dict[str, Any] | None:
    if raw is None:
        return None
    if "loss" in raw:
        raw["loss"] = _normalise_loss(raw["loss"], "loss", file)
    if "delay" in raw:
        raw["delay"] = _normalise_delay(raw["delay"])
    schedule = raw.get("schedule")
    if isinstance(schedule, list):
        for i, point in enumerate(schedule):
            if not isinstance(point, dict):
                continue
            if "loss" in point:
                over, base = point["loss"], raw.get("loss")
                if isinstance(over, dict) and "model" not in over and isinstance(base, dict):
                    over["model"] = base["model"]  # {p: 2} changes the base model's p
                point["loss"] = _normalise_loss(over, f"schedule[{i}].loss", file)
            if "delay" in point:
                point["delay"] = _normalise_delay(point["delay"])
            for section in _SECTIONS:
                if section == "delay" and point.get("delay") is None:
                    point["delay"] = copy.deepcopy(raw.get("delay")) or {}
                elif section in point:
                    point[section] = _merge(raw.get(section), point[section], section)
                elif raw.get(section) is not None:
                    point[section] = copy.deepcopy(raw[section])
    return raw


def _fill_loss_defaults(loss: LossSpec | None) -> None:
    if isinstance(loss, GilbertElliottLoss) and loss.r is None:
        loss.r = Percent(100.0 - loss.p)
    elif isinstance(loss, StateLoss) and loss.p31 is None:
        loss.p31 = Percent(100.0 - loss.p13)


def _fill_defaults(profile: NetemProfile) -> None:
    _fill_loss_defaults(profile.loss)
    for point in profile.schedule:
        _fill_loss_defaults(point.loss)


def _check_settings(delay: DelaySpec, loss: LossSpec | None, reorder: ReorderSpec | None,
                    prefix: str, file: str | None, has_trace: bool) -> None:
    if reorder is not None and reorder.percent > 0 and delay.mean == 0 and not has_trace:
        raise ConfigError(
            "expected delay.mean > 0 when reorder is set (as tc: netem reorders by sending some "
            "packets at once while delaying the others), found 0", file=file,
            field=f"{prefix}reorder.percent")
    if isinstance(loss, StateLoss):
        if loss.p13 + loss.p14 > 100.0:
            raise ConfigError(f"expected p13 + p14 <= 100 % (transitions out of state 1), "
                              f"found {loss.p13 + loss.p14:g} %", file=file,
                              field=f"{prefix}loss.p14")
        if loss.p31 is not None and loss.p31 + loss.p32 > 100.0:
            raise ConfigError(f"expected p31 + p32 <= 100 % (transitions out of state 3), "
                              f"found {loss.p31 + loss.p32:g} %", file=file,
                              field=f"{prefix}loss.p32")


def _check(profile: NetemProfile, file: str | None) -> None:
    has_trace = profile.trace is not None
    _check_settings(profile.delay, profile.loss, profile.reorder, "", file, has_trace)
    last = -1.0
    for i, point in enumerate(profile.schedule):
        if point.at <= last:
            raise ConfigError(f"expected schedule times in increasing order (after {last:g} s), "
                              f"found {point.at:g} s", file=file, field=f"schedule[{i}].at")
        last = point.at
        _check_settings(point.delay, point.loss, point.reorder, f"schedule[{i}].", file, has_trace)
    if profile.wander is not None and profile.wander.period <= 0:
        raise ConfigError("expected a positive period, found 0", file=file, field="wander.period")
    if has_trace:
        if profile.schedule:
            raise ConfigError("expected either a trace or a schedule, found both (a trace already "
                              "defines the delay at every instant)", file=file, field="schedule")
        read_trace(profile.trace, file=file)


# ---------------------------------------------------------------------------------------------
# Delay traces
# ---------------------------------------------------------------------------------------------


class TraceData(NamedTuple):
    """A parsed trace: times from the first row (ns), delays (ns), loss probabilities."""

    times_ns: tuple[int, ...]
    delays_ns: tuple[int, ...]
    loss: tuple[float, ...] | None
    period_ns: int


def _number(text: str, where: str, path: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a number, found {text!r}", file=path, field=where) from None
    if not math.isfinite(value):
        raise ConfigError(f"expected a finite number, found {text!r}", file=path, field=where)
    return value


def read_trace(trace: TraceSpec, *, file: str | None = None) -> TraceData:
    """Read and validate a delay trace CSV.

    Parameters
    ----------
    trace
        The profile's ``trace`` section (``trace.file`` absolute or relative to the cwd).
    file
        The profile file, named in errors about the section itself.

    Returns
    -------
    TraceData
        Times relative to the first row, delays and loss probabilities; ``period_ns`` is the
        span from the first to the last row (the loop period).
    """
    path = str(trace.file)
    try:
        with open(trace.file, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(ln for ln in fh if ln.strip() and not ln.startswith("#")))
    except FileNotFoundError:
        raise ConfigError(f"expected a CSV file, found no file {path}", file=file,
                          field="trace.file") from None
    except IsADirectoryError:
        raise ConfigError(f"expected a CSV file, found a directory {path}", file=file,
                          field="trace.file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"expected a UTF-8 text CSV file, found bytes that are not text "
                          f"(at byte {exc.start})", file=path) from None
    except csv.Error as exc:
        raise ConfigError(f"expected a CSV file, found {exc}", file=path) from None
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}", file=file,
                          field="trace.file") from None
    if not rows:
        raise ConfigError("expected a header row and at least one data row, found an empty file",
                          file=path)
    header = [h.strip() for h in rows[0]]
    cols = {}
    for key in ("time_column", "delay_column", "loss_column"):
        name = getattr(trace, key)
        if name is None:
            continue
        if name not in header:
            raise ConfigError(f"expected a column named {name!r} in {path}, found columns "
                              f"{', '.join(header)}", file=file, field=f"trace.{key}")
        cols[key] = header.index(name)
    times: list[int] = []
    delays: list[int] = []
    losses: list[float] = []
    t_scale, d_scale = _UNIT_NS[trace.time_unit], _UNIT_NS[trace.delay_unit]
    for n, row in enumerate(rows[1:], start=2):
        cells = [c.strip() for c in row]
        if len(cells) < len(header):
            raise ConfigError(f"expected {len(header)} columns, found {len(cells)}", file=path,
                              field=f"line {n}")
        t_text = cells[cols["time_column"]]
        t_value = _number(t_text, f"line {n}.{trace.time_column}", path)
        if abs(t_value * t_scale) > _MAX_TRACE_NS:
            raise ConfigError(f"expected a time within +-1e8 s, found {t_text}",
                              file=path, field=f"line {n}.{trace.time_column}")
        t = round(t_value * t_scale)
        d = _number(cells[cols["delay_column"]], f"line {n}.{trace.delay_column}", path)
        if d < 0:
            raise ConfigError(f"expected a non-negative delay, found {d:g}", file=path,
                              field=f"line {n}.{trace.delay_column}")
        if d * d_scale > _MAX_TRACE_NS:
            raise ConfigError(f"expected a delay of at most 1e8 s, found {d:g} {trace.delay_unit}",
                              file=path, field=f"line {n}.{trace.delay_column}")
        if times and t <= times[-1]:
            raise ConfigError(f"expected times in increasing order, found {t_text} after a "
                              "later or equal time",
                              file=path, field=f"line {n}.{trace.time_column}")
        times.append(t)
        delays.append(round(d * d_scale))
        if "loss_column" in cols:
            p = _number(cells[cols["loss_column"]], f"line {n}.{trace.loss_column}", path)
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"expected a loss probability in [0, 1], found {p:g}", file=path,
                                  field=f"line {n}.{trace.loss_column}")
            losses.append(p)
    if not times:
        raise ConfigError("expected at least one data row, found none", file=path)
    if trace.loop and len(times) < 2:
        raise ConfigError("expected at least two rows to loop over, found one", file=file,
                          field="trace.loop")
    t0 = times[0]
    rel = tuple(t - t0 for t in times)
    return TraceData(rel, tuple(delays), tuple(losses) if "loss_column" in cols else None, rel[-1])
