"""Variable delay line over a uniformly sampled signal, with linear interpolation."""

from __future__ import annotations

import math

_SNAP = 1e-9  # ticks: a delay this close to a multiple of dt reads the stored sample exactly


class DelayLine:
    """History of a signal written once per tick, read back at any delay in ``[0, max_delay]``.

    Parameters
    ----------
    dt
        Sampling period (s).
    max_delay
        Longest delay that can be read (s); longer requests are clamped to it.
    initial
        Value the history holds before it was written (the signal's rest value).

    Notes
    -----
    ``read(T)`` after ``write(y[k])`` returns ``y(t_k - T)``, interpolated linearly between the
    two neighbouring samples, so delays that are not multiples of ``dt`` (and delays below one
    tick) are honoured; a delay that is an exact multiple of ``dt`` returns the stored sample.
    """

    __slots__ = ("dt", "max_delay", "_inv_dt", "_buf", "_size", "_head", "_max_pos")

    def __init__(self, dt: float, max_delay: float, initial: float = 0.0):
        if dt <= 0:
            raise ValueError(f"delay line period must be positive, got {dt}")
        if not (max_delay >= 0 and math.isfinite(max_delay)):
            raise ValueError(f"delay line length must be finite and >= 0, got {max_delay}")
        self.dt = float(dt)
        self.max_delay = float(max_delay)
        self._inv_dt = 1.0 / self.dt
        self._max_pos = self.max_delay * self._inv_dt
        self._size = int(math.ceil(self._max_pos)) + 2
        self._buf = [float(initial)] * self._size
        self._head = 0  # index of the newest sample

    def write(self, value: float) -> None:
        head = self._head + 1
        if head == self._size:
            head = 0
        self._buf[head] = value
        self._head = head

    def read(self, delay: float) -> float:
        """Value ``delay`` seconds before the newest sample (clamped to ``[0, max_delay]``)."""
        pos = delay * self._inv_dt
        if pos <= 0.0:
            return self._buf[self._head]
        if pos > self._max_pos:
            pos = self._max_pos
        k = int(pos)
        frac = pos - k
        if frac < _SNAP:
            frac = 0.0
        elif frac > 1.0 - _SNAP:  # k * dt in floating point lands just past the sample: take it
            k += 1
            frac = 0.0
        i0 = self._head - k
        buf = self._buf
        y0 = buf[i0]  # negative indices wrap around the ring
        if frac == 0.0:
            return y0
        return y0 + frac * (buf[i0 - 1] - y0)

    def reset(self, value: float = 0.0) -> None:
        self._buf = [float(value)] * self._size
        self._head = 0
