"""How the reports print numbers: the one formatting module of :mod:`hil.analysis`.

The report (:mod:`hil.analysis.report`), its sections (:mod:`hil.analysis.transparency`,
:mod:`hil.analysis.network`, :mod:`hil.analysis.timing`) and ``hil analyze``'s console table all
format values here. This module imports nothing of the reports, so every report module can
import it at its top.
"""

from __future__ import annotations

import math
from typing import Any


def num(x: Any, digits: int = 4, scale: float = 1.0, unit: str = "") -> str:
    """A metric as report text.

    Parameters
    ----------
    x : float, int, bool, str or None
        The value. ``None`` and NaN print ``n/a``, a string prints as it is, a boolean as
        ``yes``/``no``, an integer (with ``scale`` 1) exactly.
    digits : int
        Significant digits of a float.
    scale : float
        Factor applied before printing (``1e3`` for seconds shown in ms).
    unit : str
        Unit appended after a space, if any.

    Returns
    -------
    str
        For example ``num(0.33612, 3)`` is ``'0.336'``, ``num(2.5, unit='s')`` is ``'2.5 s'``.
    """
    if x is None or isinstance(x, str):
        return "n/a" if x is None else x
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int) and scale == 1.0:
        return f"{x}{(' ' + unit) if unit else ''}"
    x = float(x) * scale
    if math.isnan(x):
        return "n/a"
    return f"{x:.{digits}g}{(' ' + unit) if unit else ''}"


def ms(x: Any) -> str:
    """A duration in seconds as milliseconds with 4 significant digits.

    Parameters
    ----------
    x : float or None
        Seconds.

    Returns
    -------
    str
        For example ``ms(0.15)`` is ``'150 ms'``; ``None`` or NaN is ``'n/a'``.
    """
    return num(x, 4, 1e3, "ms")


def percent(x: Any, resolution: float = 0.01) -> str:
    """A percentage with 3 significant digits, ``0 %`` below ``resolution`` (in %).

    Parameters
    ----------
    x : float or None
        The value in %.
    resolution : float
        Smaller magnitudes are a numerical residue, not a value a reader should weigh (a step
        response's overshoot of ``2.7e-07 %`` while it still creeps to its final value).

    Returns
    -------
    str
        For example ``percent(226.04)`` is ``'226 %'``, ``percent(2.7e-07)`` is ``'0 %'``;
        ``None`` or NaN is ``'n/a'``.
    """
    if x is not None and not isinstance(x, str) and math.isfinite(float(x)) and abs(float(x)) < resolution:
        return "0 %"
    return num(x, 3, unit="%")
