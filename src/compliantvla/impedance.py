"""Impedance gain math: pure functions and small dataclasses, no simulator, no I/O.

Everything here is what SPEC.md section 2 prescribes:

- ``alpha_force``: the force-adaptive factor in [alpha_min, 1] (default [0.2, 1]) that scales the
  coach's stiffness down as the measured force approaches the limit:

      alpha(f) = 1                                     |f| <= soft
               = 1 - (1 - alpha_min) (|f| - soft) / (limit - soft)   soft < |f| < limit
               = alpha_min                             |f| >= limit

  per axis (|f_x|, |f_y|, |f_z| each scale their own axis; the default, since the safety criterion
  is per axis) or on the norm ||f|| (one factor for all axes).
- ``critical_damping``: D = 2 zeta sqrt(K M_eff), zeta = 0.7, M_eff the diagonal of the
  operational-space inertia Lambda = (J M^-1 J^T)^-1 (``effective_mass``) or a configured mass.
- orientation coupling: K_o = 0.15 k per axis, D_o = 2 * 0.707 * sqrt(K_o) (unit rotational
  inertia, as SPEC.md writes it).
- ``GainLimits``: the hardware range (Franka's recommended Cartesian impedance maximum is 3000 N/m
  and 300 Nm/rad); out-of-range gains are clamped and reported.
- ``FirstOrderFilter``: gains move toward their targets by a fixed fraction per tick (franka_ros
  uses 0.005 at 1 kHz, a 0.2 s time constant).
- ``EnergyTank``: a passivity guard for stiffness changes (after Ferraguti et al. 2013): raising K
  while the spring is stretched injects 0.5 e^T dK e of energy; the tank pays for it from energy
  the damper dissipated earlier, and an empty tank holds K where it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ALPHA_MIN = 0.2
ZETA = 0.7
ORIENTATION_RATIO = 0.15
ORIENTATION_ZETA = 0.707
FRANKA_GAIN_FILTER_PER_TICK = 0.005


def alpha_force(
    force_n: np.ndarray,
    soft_threshold_n: float = 15.0,
    limit_n: float = 30.0,
    alpha_min: float = ALPHA_MIN,
    mode: str = "axis",
) -> np.ndarray:
    """Stiffness scale per translational axis, shape (3,), from the measured force (3,) [N].

    A non-finite force reading gives ``alpha_min`` (the most compliant choice) on the affected axes.
    """
    if not (0.0 < alpha_min <= 1.0) or not (0.0 <= soft_threshold_n < limit_n):
        raise ValueError("need 0 < alpha_min <= 1 and 0 <= soft_threshold_n < limit_n")
    f = np.asarray(force_n, dtype=np.float64)[:3]
    if mode == "axis":
        mag = np.abs(f)
    elif mode == "norm":
        with np.errstate(over="ignore"):  # a 1e300 N reading is |f| = inf (alpha_min), not a warning
            mag = np.full(3, np.linalg.norm(f))
    else:
        raise ValueError(f"alpha mode must be 'axis' or 'norm', got {mode!r}")
    mag = np.where(np.isfinite(mag), mag, np.inf)
    frac = np.clip((mag - soft_threshold_n) / (limit_n - soft_threshold_n), 0.0, 1.0)
    return 1.0 - (1.0 - alpha_min) * frac


def critical_damping(stiffness: np.ndarray, mass: np.ndarray | float, zeta: float = ZETA) -> np.ndarray:
    """D = 2 zeta sqrt(K M) elementwise."""
    k = np.maximum(np.asarray(stiffness, dtype=np.float64), 0.0)
    return 2.0 * zeta * np.sqrt(k * np.asarray(mass, dtype=np.float64))


def orientation_stiffness(stiffness_n_per_m: np.ndarray, ratio: float = ORIENTATION_RATIO) -> np.ndarray:
    """K_o = ratio * k per axis [Nm/rad] from the translational stiffness [N/m]."""
    return ratio * np.asarray(stiffness_n_per_m, dtype=np.float64)


def orientation_damping(stiffness_nm_per_rad: np.ndarray, zeta: float = ORIENTATION_ZETA) -> np.ndarray:
    """D_o = 2 zeta sqrt(K_o) [Nm s/rad] (unit rotational inertia)."""
    return critical_damping(stiffness_nm_per_rad, 1.0, zeta)


def rotational_damping_cap(inertia_kg_m2: np.ndarray, period_s: float, max_ratio: float = 0.5) -> np.ndarray:
    """The largest explicit rotational damping with D dt / I <= ``max_ratio`` [Nm s/rad].

    An explicit damper at period dt is stable on an inertia I only while D dt / I < 2; the Panda's
    wrist about the tool axis is ~0.013 kg m^2, so the unit-inertia D_o (2 * 0.707 * sqrt(K_o), ~20
    Nm s/rad at K_o = 200) gives D dt / I ~ 1.5 at 1 kHz. ``max_ratio`` 0.5 keeps a margin of 4.
    """
    return max_ratio * np.maximum(np.asarray(inertia_kg_m2, dtype=np.float64), 1e-6) / period_s


def orientation_damping_from_inertia(
    stiffness_nm_per_rad: np.ndarray,
    inertia_kg_m2: np.ndarray,
    period_s: float,
    zeta: float = ORIENTATION_ZETA,
    max_ratio: float = 0.5,
) -> np.ndarray:
    """D_o = 2 zeta sqrt(K_o I), I the rotational diagonal of Lambda, capped (``rotational_damping_cap``)."""
    inertia = np.maximum(np.asarray(inertia_kg_m2, dtype=np.float64), 1e-6)
    d = critical_damping(stiffness_nm_per_rad, inertia, zeta)
    return np.minimum(d, rotational_damping_cap(inertia, period_s, max_ratio))


def bandwidth_scale(
    mass_kg: np.ndarray, reference_mass_kg: float | None, max_scale: float = 20.0
) -> np.ndarray | None:
    """Per-axis stiffness scale M_eff / m_ref (at least 1, at most ``max_scale``); None: no scaling.

    The coach's N/m are meant for an arm whose effective mass is ``reference_mass_kg``; on an arm
    with more (LIBERO's Panda carries joint armature: ~47/15/23 kg) the same K gives a lower natural
    frequency sqrt(K / M). Scaling K by the mass ratio keeps the bandwidth, the "impedance range
    scaled to match the hardware" of the paper.
    """
    if reference_mass_kg is None:
        return None
    return np.clip(np.asarray(mass_kg, dtype=np.float64) / reference_mass_kg, 1.0, max_scale)


def operational_space_inertia(jac: np.ndarray, mass_matrix: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Lambda = (J M^-1 J^T)^-1, regularised near singularities. Shape (m, m) for J (m, n)."""
    minv_jt = np.linalg.solve(mass_matrix, jac.T)
    lam_inv = jac @ minv_jt
    return np.linalg.inv(lam_inv + eps * np.eye(lam_inv.shape[0]))


def effective_mass(jac: np.ndarray, mass_matrix: np.ndarray) -> np.ndarray:
    """The diagonal of the operational-space inertia: M_eff per Cartesian axis."""
    return np.diag(operational_space_inertia(jac, mass_matrix)).copy()


@dataclass(frozen=True)
class GainLimits:
    """The hardware's admissible gain range."""

    stiffness_min_n_per_m: float = 10.0
    stiffness_max_n_per_m: float = 3000.0
    rot_stiffness_min_nm_per_rad: float = 1.0
    rot_stiffness_max_nm_per_rad: float = 300.0

    def clamp(self, stiffness_n_per_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """Clamp translational stiffness; non-finite entries become the minimum. Returns (k, clamped)."""
        k = np.asarray(stiffness_n_per_m, dtype=np.float64).copy()
        bad = ~np.isfinite(k)
        k[bad] = self.stiffness_min_n_per_m
        out = np.clip(k, self.stiffness_min_n_per_m, self.stiffness_max_n_per_m)
        return out, bool(bad.any() or np.any(out != k))

    def clamp_rot(self, stiffness_nm_per_rad: np.ndarray) -> np.ndarray:
        return np.clip(
            stiffness_nm_per_rad, self.rot_stiffness_min_nm_per_rad, self.rot_stiffness_max_nm_per_rad
        )


class FirstOrderFilter:
    """x <- x + a (target - x) once per tick; time constant -dt / ln(1 - a)."""

    def __init__(self, initial: np.ndarray, coefficient: float = FRANKA_GAIN_FILTER_PER_TICK) -> None:
        if not 0.0 < coefficient <= 1.0:
            raise ValueError("filter coefficient must be in (0, 1]")
        self.coefficient = coefficient
        self.value = np.array(initial, dtype=np.float64)

    def reset(self, value: np.ndarray) -> None:
        self.value[...] = value

    def step(self, target: np.ndarray) -> np.ndarray:
        self.value += self.coefficient * (target - self.value)
        return self.value

    def step_fast_down(self, target: np.ndarray) -> np.ndarray:
        """Like ``step`` but a target below the value is taken at once (lower gains are the safe way)."""
        self.value += self.coefficient * (target - self.value)
        np.minimum(self.value, target, out=self.value, where=target < self.value)
        return self.value

    @staticmethod
    def time_constant_s(coefficient: float, period_s: float) -> float:
        return -period_s / math.log(1.0 - coefficient) if coefficient < 1.0 else 0.0

    @staticmethod
    def coefficient_for(time_constant_s: float, period_s: float) -> float:
        """The per-tick coefficient that gives ``time_constant_s`` at ``period_s``."""
        return 1.0 - math.exp(-period_s / time_constant_s) if time_constant_s > 0 else 1.0


@dataclass
class EnergyTank:
    """Energy budget for stiffness increases (Ferraguti-style passivity guard).

    ``energy_j`` is refilled by the energy the Cartesian damper dissipates (times ``efficiency``),
    capped at ``max_j``; a stiffness increase that would drain it below ``min_j`` is refused.
    """

    energy_j: float = 0.5
    max_j: float = 1.0
    min_j: float = 0.01
    efficiency: float = 0.9

    def refill(self, damping_power_w: float, period_s: float) -> None:
        if damping_power_w > 0 and math.isfinite(damping_power_w):
            self.energy_j = min(self.max_j, self.energy_j + self.efficiency * damping_power_w * period_s)

    def guard(self, error_m: np.ndarray, k_current: np.ndarray, k_proposed: np.ndarray) -> np.ndarray:
        """Return the stiffness to apply: ``k_proposed``, or ``k_current`` where the tank can't pay.

        Decreases are always allowed (they only release stored spring energy). Per axis, the energy
        an increase injects is 0.5 e_i^2 (k_new_i - k_i).
        """
        out = np.array(k_proposed, dtype=np.float64)
        e2 = np.asarray(error_m, dtype=np.float64) ** 2
        for i in range(out.shape[0]):
            dk = out[i] - k_current[i]
            if dk <= 0:
                continue
            cost = 0.5 * e2[i] * dk
            if self.energy_j - cost >= self.min_j:
                self.energy_j -= cost
            else:
                out[i] = k_current[i]
        return out
