"""What produced a recording and its report: the ``provenance`` section of ``metrics.json``.

Read from the recording's ``hil.run`` metadata (:func:`hil.provenance.run_metadata`: package
version, command, host, seed, overrides, rate) and from the scenario the analysis used (the
network profiles' seeds), plus what the analysis itself added (its own overrides, a scenario
given instead of the recorded one, the version that analysed it). A recording from an older
version lacks some keys: they are ``None`` and the report says "not recorded".
"""

from __future__ import annotations

import json
import math
from typing import Any

from hil.analysis.formatting import num

__all__ = ["report_blocks", "section"]


def _float(text: str | None) -> float | None:
    try:
        x = float(text) if text not in (None, "") else None
    except ValueError:
        return None
    return x if x is not None and math.isfinite(x) else None


def _list(text: str | None) -> list[str] | None:
    if text in (None, ""):
        return None
    try:
        got = json.loads(text)
    except json.JSONDecodeError:
        return [text]
    return [str(x) for x in got] if isinstance(got, list) else [str(got)]


def _profile_seed(profile: Any) -> int | None:
    from hil.netem import NetemSampler

    try:
        return int(NetemSampler(profile).seed)
    except Exception:  # noqa: BLE001 - a seed the sampler cannot take is reported as unknown
        return None


def section(meta: dict[str, str], scen: Any, scenario_given: bool = False) -> dict[str, Any]:
    """The ``provenance`` metrics of a recording.

    Parameters
    ----------
    meta : dict
        The recording's ``hil.run`` metadata record (strings).
    scen : Scenario or None
        The scenario the analysis used.
    scenario_given : bool
        The scenario was given to the analysis (``--scenario``) instead of the recorded one.

    Returns
    -------
    dict
        ``scenario``, ``scenario_path``, ``scenario_source``, ``overrides`` (the run's),
        ``analysis_overrides``, ``seeds`` (``scenario``, ``forward_profile``,
        ``backward_profile``), ``hil_version``, ``analysed_with``, ``command``, ``host``,
        ``platform``, ``python``, ``rate_hz``, ``duration_s``, ``source``, ``rig``,
        ``device_model``; ``None`` where the recording does not say.
    """
    from hil import __version__

    seed = meta.get("seed")
    seeds: dict[str, Any] = {"scenario": int(seed) if seed and seed.lstrip("-").isdigit() else None,
                             "forward_profile": None, "backward_profile": None}
    if scen is not None:
        if seeds["scenario"] is None:
            seeds["scenario"] = scen.spec.seed
        seeds["forward_profile"] = _profile_seed(scen.forward)
        seeds["backward_profile"] = _profile_seed(scen.backward)
    return {
        "scenario": meta.get("scenario") or (scen.name if scen is not None else None),
        "scenario_path": meta.get("scenario_path") or None,
        "scenario_source": "given to the analysis" if scenario_given else (
            "recording" if scen is not None else "none"),
        "overrides": _list(meta.get("overrides")),
        "analysis_overrides": list(scen.overrides) if scen is not None else [],
        "seeds": seeds,
        "hil_version": meta.get("hil_version") or None,
        "analysed_with": __version__,
        "command": meta.get("command") or None,
        "host": meta.get("host") or None,
        "platform": meta.get("platform") or None,
        "python": meta.get("python") or None,
        "rate_hz": _float(meta.get("rate_hz")) or (float(scen.spec.rate) if scen is not None else None),
        "duration_s": _float(meta.get("duration_s")),
        "source": meta.get("source") or None,
        "rig": meta.get("rig") or None,
        "device_model": meta.get("device_model") or None,
    }


def _text(x: Any) -> str:
    return "not recorded" if x is None else x if isinstance(x, str) else num(x)


def _command_label(p: dict[str, Any]) -> str:
    """``command``, or what the command is when it is not the one a user typed: in a ``hil run``
    recording it is the recorder's (``hil record ...``), one of the processes the run started."""
    cmd = p.get("command") or ""
    if p.get("source") == "hil run" and " record " in f" {cmd} ":
        return "command (the recorder's, started by hil run; all: the run's commands.sh)"
    return "command"


def report_blocks(m: dict[str, Any]) -> list[tuple]:
    """The report's provenance block: what produced the recording and this report."""
    p = m.get("provenance")
    if not p:
        return []
    seeds = p.get("seeds") or {}
    over = p.get("overrides")
    rows = [
        ["scenario", f"{_text(p.get('scenario'))}" + (f" ({p['scenario_path']})" if p.get("scenario_path") else "")
         + ("" if p.get("scenario_source") == "recording" else f"; scenario {p.get('scenario_source')}")],
        ["overrides (run)", "not recorded" if over is None else (", ".join(over) or "none")],
        ["overrides (analysis)", ", ".join(p.get("analysis_overrides") or []) or "none"],
        ["seeds", f"scenario {_text(seeds.get('scenario'))}, forward profile {_text(seeds.get('forward_profile'))}, "
                  f"backward profile {_text(seeds.get('backward_profile'))}"],
        ["hil version", f"{_text(p.get('hil_version'))} (recorded), {_text(p.get('analysed_with'))} (analysed)"],
        [_command_label(p), _text(p.get("command"))],
        ["host", f"{_text(p.get('host'))}; {_text(p.get('platform'))}, Python {_text(p.get('python'))}"],
        ["rate", f"{_text(p.get('rate_hz'))} Hz, {_text(p.get('duration_s'))} s"
                 + (f"; {p['source']}" if p.get("source") else "")
                 + (f", rig {p['rig']}" if p.get("rig") else "")
                 + (f", device model {p['device_model']}" if p.get("device_model") else "")],
    ]
    return [("h2", "Provenance"), ("table", ["what", "value"], rows)]
