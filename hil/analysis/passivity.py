"""Passivity observer of the communication channel (after Hannaford & Ryu, 2002).

The channel is the two-port between the master site and the slave site: the scaled, delayed
position path ``x_d = K_p x_m(t - T_ms)`` and force path ``F_r = K_f F_e(t - T_sm)``. Its port
variables (effort, flow), with power counted positive *into* the channel:

master port
    effort ``F_r`` (the reflected force the channel presents to the master side), flow
    ``v_m`` (the master velocity it takes in): power in ``P_m = F_r v_m``. ``F_r`` has the sign
    of the environment's reaction, so pushing into the environment (``v_m > 0``,
    ``F_r > 0``) is work done *on* the channel;
slave port
    effort ``F_e`` (the measured contact force the channel takes in), flow ``v_d = K_p
    v_m(t - T_ms)`` (the velocity command it delivers to the slave controller, as the slave
    received it): power out ``P_s = F_e v_d``.

With scaling the delay-free channel is an ideal transformer only in scaled coordinates: it
takes ``K_f F_e v_m`` in and gives ``K_p F_e v_m`` out. The slave port is therefore referred to
the master side by the power scaling ``K_f / K_p``, which makes the delay-free scaled channel
lossless, so that what the observer sees is what the *delays* (and losses, holds, fades) do:

``E(t_n) = sum_{k <= n} (F_r v_m - (K_f / K_p) F_e v_d)(t_k) (t_{k+1} - t_k)``    (J, N m rad)

the discrete passivity observer. ``E(t) >= 0`` for all ``t`` (starting from rest) means the
channel never gave out more energy than it took in: it stayed **passive**. A negative ``E`` is
energy the channel generated. The verdict allows a tolerance, :data:`REL_TOL` (1 %) of the energy
that passed the master port (``integral |P_m| dt``, either way): the observer's rectangle rule
and the slave signals interpolated onto the master ticks leave residues (of the order of 0.1 %)
that are not energy the channel made, while what a delay generates is of another order (15 % for the
paper's case II). Passivity is sufficient for stability with passive terminations,
not necessary: a delayed channel is generally *not* passive (Anderson & Spong), and the Smith
predictor does not make it so; this observer shows how far it is from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: ``passive`` allows the channel to generate up to this fraction of the energy that passed the
#: master port (module notes).
REL_TOL = 0.01


@dataclass
class PassivityResult:
    """Observed channel energy over time.

    Attributes
    ----------
    t
        Tick times (s).
    energy
        ``E(t)`` (J): master-port energy in minus the referred slave-port energy out.
    energy_in, energy_out
        The two cumulative terms.
    """

    t: np.ndarray
    energy: np.ndarray
    energy_in: np.ndarray
    energy_out: np.ndarray
    scale: float
    tolerance: float
    flowed: float = 0.0
    rel_tol: float = REL_TOL

    @property
    def min_energy(self) -> float:
        return float(self.energy.min()) if self.energy.size else math.nan

    @property
    def generated(self) -> float:
        """Energy the channel generated (J): ``max(0, -min E)``."""
        return max(0.0, -self.min_energy) if self.energy.size else 0.0

    @property
    def passive(self) -> bool:
        """The channel generated at most :attr:`tolerance`."""
        return bool(self.energy.size == 0 or self.generated <= self.tolerance)

    def to_dict(self) -> dict[str, Any]:
        if self.energy.size == 0:
            return {"available": False}
        i = int(np.argmin(self.energy))
        total_in = self.flowed
        return {
            "ports": "master (F_r, v_m) in, slave (F_e, v_d) out, referred by K_f/K_p",
            "power_scale_kf_over_kp": self.scale,
            "min_energy_j": self.min_energy,
            "min_energy_at_s": float(self.t[i]),
            "final_energy_j": float(self.energy[-1]),
            "energy_in_j": float(self.energy_in[-1]),
            "energy_out_j": float(self.energy_out[-1]),
            "abs_power_in_integral_j": total_in,
            "generated_energy_j": self.generated,
            "generated_fraction": (self.generated / total_in) if total_in > 0 else 0.0,
            "tolerance_fraction": self.rel_tol,
            "tolerance_j": self.tolerance,
            "passive": self.passive,
        }


def passivity_observer(
    t: np.ndarray,
    f_r: np.ndarray,
    v_m: np.ndarray,
    f_e: np.ndarray,
    v_d: np.ndarray,
    *,
    k_p: float,
    k_f: float,
    rel_tol: float = REL_TOL,
) -> PassivityResult:
    """Energy ``E(t)`` the channel has absorbed (see the module notes).

    Parameters
    ----------
    t
        Master tick times (s, increasing).
    f_r, v_m
        Master port: reflected force and master velocity at the ticks.
    f_e, v_d
        Slave port: measured contact force and received velocity command, at the same ticks.
    k_p, k_f
        Position and force scaling.
    rel_tol
        ``passive`` allows the channel to generate ``rel_tol * integral |P_m| dt`` (the energy
        that passed the master port; default :data:`REL_TOL`, see the module notes).

    Returns
    -------
    PassivityResult
    """
    t = np.asarray(t, dtype=float)
    if t.size == 0:
        z = np.zeros(0)
        return PassivityResult(z, z, z, z, k_f / k_p if k_p else math.nan, 0.0, 0.0, rel_tol)
    dt = np.diff(t, append=t[-1] + (np.median(np.diff(t)) if t.size > 1 else 0.0))
    scale = k_f / k_p
    p_in = np.nan_to_num(f_r * v_m)
    p_out = np.nan_to_num(scale * f_e * v_d)
    e_in = np.cumsum(p_in * dt)
    e_out = np.cumsum(p_out * dt)
    flowed = float(np.sum(np.abs(p_in) * dt))
    tol = rel_tol * flowed + 1e-15
    return PassivityResult(t, e_in - e_out, e_in, e_out, scale, tol, flowed, rel_tol)


def headline(d: dict[str, Any]) -> str:
    """The passivity verdict as a sentence, from :meth:`PassivityResult.to_dict`'s keys.

    For example ``"generated 0.0134 J, 15.3 % of the 0.0873 J that passed the master port
    (tolerance 1 %): not passive"``; a residue within the tolerance reads ``"... : passive
    (within the tolerance)"``. The scale is ``integral |P_m| dt``, the energy through the master
    port either way: an unstable run's master port gives out more than it takes in, so its net
    "in" is negative.
    """
    if not d.get("available", True) or "generated_energy_j" not in d:
        return "not available"
    gen, frac = d["generated_energy_j"], d["generated_fraction"]
    flowed, tol = d["abs_power_in_integral_j"], d["tolerance_fraction"]
    if gen <= 0:
        return f"generated no energy ({flowed:.3g} J passed the master port): passive"
    verdict = ("passive (within the tolerance)" if d["passive"] else "not passive")
    return (f"generated {gen:.3g} J, {100 * frac:.3g} % of the {flowed:.3g} J that passed the master port "
            f"(tolerance {100 * tol:g} %): {verdict}")


def section(an: Any, sig: Any, k_p: float, k_f: float, how: str) -> dict[str, Any]:
    """The ``stability.passivity`` metrics of an analysis (sets ``an.passivity``)."""
    if not {"f_e", "v_d"} <= sig.slave.keys() or not (math.isfinite(k_p) and math.isfinite(k_f) and k_p):
        return {"available": False, "reason": "needs the slave telemetry and the scalings"}
    an.passivity = passivity_observer(
        sig.t,
        sig.master["f_r"],
        sig.master["v_m"],
        sig.slave["f_e"],
        sig.slave["v_d"],
        k_p=k_p,
        k_f=k_f,
    )
    return {"available": True, "scalings": how, **an.passivity.to_dict()}
