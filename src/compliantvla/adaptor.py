"""The CompliantVLA adaptor: policy targets + coach advice + force-adaptive VIC, per tick.

Three rates, one safety path:

- env step (20 Hz): ``set_action`` turns one action row into a Cartesian target relative to the
  current TCP pose; ``on_env_step`` collects coach advice and schedules the next coach request
  (the coach runs in its own thread, see ``coach.runner``);
- tick (1 kHz): ``tick`` computes alpha_force from the wrench, the filtered and clamped coach
  stiffness times alpha, guards stiffness increases with the energy tank, derives critical damping
  from Lambda and the orientation gains, and calls the controller. No I/O, no waiting, no logging.

Gain pipeline per tick (SPEC.md section 2)::

    K_coach  = clamp(K_VLM, hardware range)          (at env-step rate, when advice changes)
    K_filt  <- K_filt + 0.005 (K_coach - K_filt)      (franka_ros filter: 0.2 s time constant)
    alpha    = alpha_force(F)                          (drops at once, recovers with ~50 ms)
    K_final  = tank_guard(K_filt * alpha)              (held where the tank cannot pay)
    D_final  = 2 zeta sqrt(K_final M_eff),  M_eff = diag(Lambda)[:3], zeta = 0.7
    K_o      = 0.15 K_final,  D_o = 2 * 0.707 sqrt(K_o)  (SPEC's unit inertia; the inertia-aware
               modes "unit_capped" / "lambda" measured worse on ManiSkill T1, docs/RESULTS.md)
    with a reference mass m_ref, by the task's rotation_scale: "inertia" (LIBERO, ManiSkill):
               K_o = 0.15 K * I_o / (0.15 m_ref), 1x-20x, out of contact, 0.15 K in contact,
               D_o = 2 zeta_o sqrt(K_o I_o), I_o = diag(Lambda)[3:] (zeta_o the task's
               orientation_zeta: 0.707, ManiSkill 2.5); "none" (our MuJoCo arm): 0.15 of the
               unscaled K, unit inertia; "translation": 0.15 of the scaled K, unit inertia

Gain decreases pass the filter at once (``fast_gain_decrease``; the safe direction), increases go
through the filter and the tank. With ``reference_mass_kg`` (the task's: LIBERO 10 kg, ManiSkill
3.5 kg, our MuJoCo arm 7 kg), K_final is scaled by M_eff / m_ref per axis (1x-5x) out of contact so
free motion keeps the baseline controller's bandwidth.

The Cartesian target is "measured pose + row" per env step (the OSC convention) by default; with
``MotionConfig(enabled=True)`` it is ``motion.EquilibriumTarget``: the rows' deltas integrated with
a bounded lead, ramped within the env step, the lead clipped to a force budget in contact. With
``ApproachConfig(enabled=True)`` the ``motion.ApproachLimiter`` brakes the TCP to the ISO/TS 15066
first-touch speed where a touch is expected. Both opt-in (measured, docs/RESULTS.md).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from compliantvla import impedance as imp
from compliantvla import kernels
from compliantvla.coach.base import Advice, Coach, CoachInput, Phase
from compliantvla.coach.rules import RuleCoach
from compliantvla.coach.runner import CoachRunner
from compliantvla.controller import (
    LAMBDA_REGULARISATION,
    ROTATION_TOLERANCE,
    ControllerConfig,
    Gains,
    ImpedanceController,
)
from compliantvla.formats import (
    ALPHA_MODES,
    ORIENTATION_DAMPING_MODES,
    ROTATION_SCALE_MODES,
    ImpedanceRange,
    RobotState,
    check_choice,
    deltas_to_target,
    row_deltas,
)
from compliantvla.motion import ApproachConfig, ApproachLimiter, EquilibriumTarget, MotionConfig

log = logging.getLogger(__name__)

DEFAULT_SOFT_THRESHOLD_N = 20.0  # alpha's soft threshold at the default 30 N limit (AdaptorConfig)


@dataclass(frozen=True)
class AdaptorConfig:
    """Every knob of the adaptor, with units."""

    force_limit_n: float = 30.0
    # where alpha starts to drop; None: soft_threshold_n, min(20 N, 2/3 of the limit) (20 N at 30 N)
    alpha_soft_threshold_n: float | None = None
    alpha_min: float = imp.ALPHA_MIN
    alpha_mode: str = "axis"  # formats.ALPHA_MODES: per axis or from |F| (impedance.alpha_force)
    alpha_recovery_time_s: float = 0.05
    gain_filter_per_tick: float = imp.FRANKA_GAIN_FILTER_PER_TICK
    zeta: float = imp.ZETA
    orientation_ratio: float = imp.ORIENTATION_RATIO
    # D_o's damping ratio (on unit inertia, or on I_o where the gains follow the wrist's inertia);
    # None: the task's (TaskSpec.orientation_zeta), else imp.ORIENTATION_ZETA (0.707)
    orientation_zeta: float | None = None
    fixed_effective_mass_kg: float | None = None  # None: M_eff from Lambda
    limits: imp.GainLimits = field(default_factory=imp.GainLimits)
    energy_tank: bool = True
    tank_initial_j: float = 0.5
    tank_max_j: float = 1.0
    tank_min_j: float = 0.01
    tank_efficiency: float = 0.9
    physics_period_s: float = 0.001
    coach_period_s: float = 0.5
    coach_timeout_s: float = 5.0
    coach_grace_s: float = 2.0
    # Simulation only: wall seconds an env step may give an instant in-process coach to finish
    # (``CoachRunner.lockstep_s``), for runs that reproduce on a loaded machine. 0 on a robot.
    coach_lockstep_s: float = 0.0
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    # off by default: measured, it helps R1/R2 and hurts the closed-loop LIBERO/ManiSkill stand-ins
    motion: MotionConfig = field(default_factory=MotionConfig)
    control_period_s: float = 0.05  # env step period (the ramp spans one step)
    fast_gain_decrease: bool = True
    # "unit_capped": SPEC's 2 * 0.707 sqrt(K_o) (unit inertia), capped at max_ratio I_o / dt with
    # I_o = diag(Lambda)[3:] (discrete-time stability on a light wrist); "unit": uncapped (as landed);
    # "lambda": 2 * 0.707 sqrt(K_o I_o), capped. Both capped modes measured to destabilise T1
    # (docs/RESULTS.md): the landed "unit" stays the default.
    orientation_damping: str = "unit"
    orientation_damping_max_ratio: float = 0.5  # cap on D_o dt / I_o
    # None: the task's (TaskSpec.contact_stiffness_n_per_m / reference_mass_kg)
    contact_stiffness_n_per_m: float | None = None
    reference_mass_kg: float | None = None
    max_stiffness_scale: float = 5.0
    # The bandwidth scale is for free motion: in contact the force is K times the error, so there K
    # stays in the coach's N/m (contact = the low-passed |F| above the motion config's onset, held
    # for its contact_hold_s).
    scale_in_contact: bool = False
    # With a reference mass, the orientation gains (formats.ROTATION_SCALE_MODES): "inertia" scales
    # K_o by I_o / I_ref (I_o = diag(Lambda)[3:], I_ref = orientation_ratio * reference_mass_kg:
    # the same bandwidth as the translation, e.g. OSC's sqrt(150) rad/s on LIBERO at 1500 N/m) and
    # damps it on I_o (LIBERO's wrist carries 1-90 kg m^2 of armature: the unit-inertia D_o leaves
    # it at zeta ~0.2); "translation": the translational axes' mass scale, unit-inertia damping.
    # None: the task's (TaskSpec.rotation_scale: "inertia", our MuJoCo arm "none").
    rotation_scale: str | None = None
    max_rotation_scale: float = 20.0
    # contact as the adaptor sees it, at the tick: the 20 ms low-passed |F| above the onset
    # ("touching"), held for contact_hold_s ("in contact"; the force budget and the bandwidth
    # scale use it, the approach limiter brakes a hand that left the surface within it)
    contact_onset_force_n: float = 5.0
    contact_hold_s: float = 0.5
    approach: ApproachConfig = field(default_factory=ApproachConfig)
    # With the per-step target: out of contact the damper acts on v - v_row (the row's translation
    # over the env step), not on v, so a well-damped arm is not held back from the commanded motion
    row_feedforward: bool = False

    def __post_init__(self) -> None:
        check_choice("AdaptorConfig.orientation_damping", self.orientation_damping, ORIENTATION_DAMPING_MODES)
        check_choice("AdaptorConfig.alpha_mode", self.alpha_mode, ALPHA_MODES)
        if self.rotation_scale is not None:
            check_choice("AdaptorConfig.rotation_scale", self.rotation_scale, ROTATION_SCALE_MODES)
        if self.max_rotation_scale < 1.0:
            raise ValueError(f"max_rotation_scale must be >= 1, got {self.max_rotation_scale}")
        if self.max_stiffness_scale < 1.0:
            raise ValueError(f"max_stiffness_scale must be >= 1, got {self.max_stiffness_scale}")
        if self.orientation_zeta is not None and not self.orientation_zeta > 0.0:
            raise ValueError(f"orientation_zeta must be > 0, got {self.orientation_zeta}")
        if not self.force_limit_n > 0.0:
            raise ValueError(f"the force limit must be > 0 N, got {self.force_limit_n:g}")
        if not 0.0 <= self.soft_threshold_n < self.force_limit_n:
            raise ValueError(
                f"alpha_soft_threshold_n must lie in [0, force_limit_n), got {self.soft_threshold_n:g} N "
                f"with a {self.force_limit_n:g} N limit"
            )

    @property
    def soft_threshold_n(self) -> float:
        """Force [N] above which alpha drops: ``alpha_soft_threshold_n``, or when that is None
        ``min(20 N, 2/3 force_limit_n)``: the paper's 20 N below the default 30 N limit, and the
        same 2:3 ratio for a lower limit (a 15 N limit softens from 10 N)."""
        if self.alpha_soft_threshold_n is not None:
            return self.alpha_soft_threshold_n
        return min(DEFAULT_SOFT_THRESHOLD_N, self.force_limit_n * 2.0 / 3.0)

    def for_task(self, task) -> AdaptorConfig:
        """This config with the task's rates and motion model filled in where it leaves them open."""
        cfg = self.for_physics_rate(task.physics_hz)
        return replace(
            cfg,
            control_period_s=1.0 / task.control_hz,
            contact_stiffness_n_per_m=(
                task.contact_stiffness_n_per_m
                if cfg.contact_stiffness_n_per_m is None
                else cfg.contact_stiffness_n_per_m
            ),
            reference_mass_kg=task.reference_mass_kg
            if cfg.reference_mass_kg is None
            else cfg.reference_mass_kg,
            orientation_zeta=task.orientation_zeta if cfg.orientation_zeta is None else cfg.orientation_zeta,
            rotation_scale=task.rotation_scale if cfg.rotation_scale is None else cfg.rotation_scale,
        )

    def for_physics_rate(self, physics_hz: float) -> AdaptorConfig:
        """This config for a tick of ``1 / physics_hz`` s (LIBERO: 500 Hz), same behaviour in time.

        The per-tick quantities are rescaled so their time constants stay the same: the gain filter
        coefficient (0.005 per 1 ms: tau = 0.2 s) and the torque rate limit (1 Nm per 1 ms).
        """
        period_s = 1.0 / physics_hz
        if abs(period_s - self.physics_period_s) < 1e-12:
            return self
        ratio = period_s / self.physics_period_s
        ctrl = self.controller
        return replace(
            self,
            physics_period_s=period_s,
            gain_filter_per_tick=1.0 - (1.0 - self.gain_filter_per_tick) ** ratio,
            controller=replace(
                ctrl, torque_rate_limit_nm_per_tick=ctrl.torque_rate_limit_nm_per_tick * ratio
            ),
        )


class Adaptor:
    """Wraps any end-effector-delta policy's actions with coached, force-adaptive compliance."""

    def __init__(
        self,
        coach: Coach | None = None,
        impedance_range: ImpedanceRange | None = None,
        config: AdaptorConfig | None = None,
        fallback: Coach | None = None,
    ) -> None:
        self.config = cfg = config or AdaptorConfig()
        self.coach = coach if coach is not None else RuleCoach()  # a coach may be falsy (len 0)
        self.impedance_range = impedance_range or ImpedanceRange(300.0, 1500.0)
        self.runner = CoachRunner(
            self.coach,
            fallback=fallback if fallback is not None else RuleCoach(),
            period_s=cfg.coach_period_s,
            timeout_s=cfg.coach_timeout_s,
            grace_s=cfg.coach_grace_s,
            lockstep_s=cfg.coach_lockstep_s,
        )
        self.controller = ImpedanceController(cfg.controller)
        self.target = EquilibriumTarget(cfg.motion, cfg.control_period_s, cfg.physics_period_s)
        self.approach = ApproachLimiter(cfg.approach)
        self.touching = False
        self._brake_wrench = np.zeros(6)
        self._guarded_target = np.zeros(3)
        self._soft_threshold_n = cfg.soft_threshold_n  # resolved once, not per tick
        # how the orientation gains follow the reference mass (ROTATION_SCALE_MODES; None: as
        # for_task leaves it without a task, "inertia"); without one they are never scaled
        self._rot_mode = (cfg.rotation_scale or "inertia") if cfg.reference_mass_kg is not None else "none"
        self._rot_zeta = imp.ORIENTATION_ZETA if cfg.orientation_zeta is None else cfg.orientation_zeta
        self._ref_inertia_kg_m2 = (
            cfg.orientation_ratio * cfg.reference_mass_kg if cfg.reference_mass_kg is not None else None
        )
        self._target_twist = np.zeros(6)
        self._row_twist = np.zeros(6)
        self.m_eff = np.ones(6)
        self.in_contact = False
        self._last_contact_s = -np.inf
        self._alpha_recover = imp.FirstOrderFilter.coefficient_for(
            cfg.alpha_recovery_time_s, cfg.physics_period_s
        )
        self.target_pos_base_m = np.zeros(3)
        self.target_rot_base = np.eye(3)
        self.gripper = -1.0
        self.commanded_motion_m = np.zeros(3)
        self.advice: Advice | None = None
        self.using_fallback = False
        self.clamp_events = 0
        self._k_coach = np.full(3, self.impedance_range.max_n_per_m)
        self._k_filter = imp.FirstOrderFilter(self._k_coach, cfg.gain_filter_per_tick)
        self.alpha = np.ones(3)
        self.k_final = self._k_coach.copy()
        self.tank = self._new_tank()
        self.gains = Gains()
        # Largest low-passed |F| since the last coach input, for the coach's contact evidence. The
        # 20 ms low-pass keeps the hand's own inertial load (the sensor carries the hand: ~0.8 kg
        # times a few m/s^2 when the arm starts or stops) from reading as contact.
        self._force_peak = np.zeros(3)
        self._force_peak_sq = 0.0
        self._force_lp = np.zeros(3)
        self._force_lp_coef = imp.FirstOrderFilter.coefficient_for(0.02, cfg.physics_period_s)
        # the compiled tick (kernels.py) where numba is installed and the config is one it covers
        self.compiled = (
            kernels.use_compiled() and kernels.compiled_tick_supported(cfg) and self._valid_alpha()
        )
        if self.compiled:
            kernels.warm_up()  # its first call's load or compile, here and not in the 1 kHz loop
            self._init_compiled()

    def _valid_alpha(self) -> bool:
        """Whether alpha's parameters are valid (else the reference tick raises alpha_force's error)."""
        cfg = self.config
        try:
            imp.alpha_force(np.zeros(3), self._soft_threshold_n, cfg.force_limit_n, cfg.alpha_min)
        except ValueError:
            return False
        return True

    # --- the compiled tick's memory (kernels.adaptor_tick) --------------------------------------

    def _init_compiled(self) -> None:
        cfg, c = self.config, self.controller
        ccfg = cfg.controller
        p = np.zeros(kernels.N_PARAMS)
        p[kernels.P_FORCE_LP_COEF] = self._force_lp_coef
        p[kernels.P_SOFT_N] = self._soft_threshold_n
        p[kernels.P_LIMIT_N] = cfg.force_limit_n
        p[kernels.P_ALPHA_MIN] = cfg.alpha_min
        p[kernels.P_ALPHA_NORM] = cfg.alpha_mode == "norm"
        p[kernels.P_ALPHA_RECOVER] = self._alpha_recover
        p[kernels.P_FILTER_COEF] = self._k_filter.coefficient
        p[kernels.P_FAST_DOWN] = cfg.fast_gain_decrease
        p[kernels.P_ONSET_SQ] = cfg.contact_onset_force_n**2
        p[kernels.P_HOLD_S] = cfg.contact_hold_s
        p[kernels.P_REF_MASS] = kernels.none_as_nan(cfg.reference_mass_kg)
        p[kernels.P_SCALE_IN_CONTACT] = cfg.scale_in_contact
        p[kernels.P_MAX_SCALE] = cfg.max_stiffness_scale
        p[kernels.P_K_MIN] = cfg.limits.stiffness_min_n_per_m
        p[kernels.P_TANK] = cfg.energy_tank
        p[kernels.P_TANK_MIN_J] = cfg.tank_min_j
        p[kernels.P_TANK_MAX_J] = cfg.tank_max_j
        p[kernels.P_TANK_EFF] = cfg.tank_efficiency
        p[kernels.P_FIXED_MASS] = kernels.none_as_nan(cfg.fixed_effective_mass_kg)
        p[kernels.P_ZETA] = cfg.zeta
        p[kernels.P_ROT_K_MIN] = cfg.limits.rot_stiffness_min_nm_per_rad
        p[kernels.P_ROT_K_MAX] = cfg.limits.rot_stiffness_max_nm_per_rad
        p[kernels.P_ROT_MODE] = kernels.ROT_SCALE_MODES[self._rot_mode]
        p[kernels.P_ORIENTATION_RATIO] = cfg.orientation_ratio
        p[kernels.P_REF_INERTIA] = kernels.none_as_nan(self._ref_inertia_kg_m2)
        p[kernels.P_MAX_ROT_SCALE] = cfg.max_rotation_scale
        p[kernels.P_ROT_DAMPING_MODE] = kernels.ROT_DAMPING_MODES[cfg.orientation_damping]
        p[kernels.P_PERIOD_S] = cfg.physics_period_s
        p[kernels.P_ROT_ZETA] = self._rot_zeta
        p[kernels.P_ROT_MAX_RATIO] = cfg.orientation_damping_max_ratio
        p[kernels.P_MIN_INERTIA] = ccfg.min_effective_inertia
        p[kernels.P_MAX_INERTIA] = ccfg.max_effective_inertia
        p[kernels.P_MAX_MASS_TRACE] = c.n * ccfg.max_joint_inertia_kg_m2
        p[kernels.P_REG] = LAMBDA_REGULARISATION
        p[kernels.P_NS_K] = ccfg.nullspace_stiffness_nm_per_rad
        p[kernels.P_NS_D] = ccfg.nullspace_damping_nms_per_rad
        p[kernels.P_NS_DAMP_NULL] = ccfg.nullspace_damp_null_velocity
        p[kernels.P_MAX_POS_ERR] = kernels.none_as_nan(ccfg.max_position_error_m)
        p[kernels.P_MAX_ORI_ERR] = kernels.none_as_nan(ccfg.max_orientation_error_rad)
        p[kernels.P_RATE_LIMIT] = ccfg.torque_rate_limit_nm_per_tick
        self._kp = p
        self._kscal = np.zeros(kernels.N_SCALARS)
        self._kvec = np.zeros((9, 3))
        self._kctl = np.zeros((7, c.n))
        self._klam = np.eye(6)
        self._kminv = np.zeros((c.n, 6))
        self._kmass = np.eye(c.n)
        self._kwork = np.empty((c.n, c.n))
        self._kperm = np.empty(c.n, dtype=np.int64)
        self._kscratch = np.empty(kernels.SCRATCH_SIZE)
        self._ktau = np.zeros(c.n)
        self._ksynced = False
        # adaptor_tick's arguments after the state's and the targets: fixed arrays, bound once
        self._kargs = (
            p,
            self._kscal,
            self._kvec,
            self._kctl,
            c._centre,
            c._inv_half,
            self._kminv,
            self._klam,
            self._kmass,
            self._kwork,
            self._kperm,
            self._kscratch,
            self._ktau,
        )

    def _sync_compiled(self) -> None:
        """Move the tick's read-outs (alpha, K final, the gains, the controller's memory) into the
        compiled tick's buffers, values kept, and point the attributes at them: the kernel updates
        them in place. Runs after anything that reassigned them (reset, a reference tick)."""
        v, ctl, c, g = self._kvec, self._kctl, self.controller, self.gains
        rows = (
            self._force_lp,
            self._force_peak,
            self.alpha,
            self._k_filter.value,
            self.k_final,
            g.stiffness_n_per_m,
            g.damping_ns_per_m,
            g.rot_stiffness_nm_per_rad,
            g.rot_damping_nms_per_rad,
        )
        for i, row in enumerate(rows):
            v[i] = row
        self._force_lp, self._force_peak, self.alpha, self._k_filter.value, self.k_final = v[:5]
        g.stiffness_n_per_m, g.damping_ns_per_m, g.rot_stiffness_nm_per_rad, g.rot_damping_nms_per_rad = v[5:]
        ctl[0], ctl[1], ctl[2], ctl[6] = c._tau_prev, c.q_nominal, c._gravity_good, c.torque_limit
        ctl[3, :6], ctl[4, :6], ctl[5, :6] = c.last_error, c.last_twist, c._m_eff
        c._tau_prev, c.q_nominal, c._gravity_good = ctl[0], ctl[1], ctl[2]
        c.last_error, c.last_twist, c._m_eff = ctl[3, :6], ctl[4, :6], ctl[5, :6]
        self.m_eff = c._m_eff
        self._klam[:] = c.last_lambda
        self._kminv[:] = c._minv_jt
        self._kmass[:] = c._mass_good
        c.last_lambda, c._minv_jt, c._mass_good = self._klam, self._kminv, self._kmass
        self._ksynced = True

    def _tick_compiled(self, state: RobotState) -> np.ndarray | None:
        """``kernels.adaptor_tick``; None where it committed nothing (the reference tick then runs)."""
        self.enter_compiled()
        status = kernels.adaptor_tick(
            state.q_rad,
            state.dq_rad_per_s,
            state.tcp_pos_base_m,
            state.tcp_rot_base,
            state.jac_base,
            state.mass_matrix,
            state.coriolis_nm,
            state.gravity_nm,
            state.wrench_base_n,
            float(state.time_s),
            *self.compiled_args(),
        )
        if status != kernels.STATUS_OK:
            return None
        self.leave_compiled()
        return self._ktau  # no allocation per tick: valid until the next tick (callers apply it now)

    # --- the compiled tick driven from a compiled loop (kernels.fused_ticks) -------------------

    def fusable(self) -> bool:
        """Whether a compiled physics loop may run this adaptor's ticks (``kernels.fused_ticks``):
        the compiled tick covers the configuration, no posture target is pending, and ``tick`` is
        this class's own (a subclass or wrapper that overrides it gets it called every tick)."""
        own_tick = type(self).tick is _ADAPTOR_TICK
        return self.compiled and own_tick and not self.controller._q_nominal_pending

    def enter_compiled(self) -> None:
        """Before compiled ticks: the kernel's buffers hold the adaptor's memory, its scalars too."""
        if not self._ksynced:
            self._sync_compiled()
        # the kernel's scalars (kernels.S_*): tank, peak^2, last contact first; one call each way
        self._kscal[:3] = (self.tank.energy_j, self._force_peak_sq, self._last_contact_s)

    def compiled_args(self) -> tuple:
        """``kernels.adaptor_tick``'s arguments after the state's and the time."""
        return (self._k_coach, self.target_pos_base_m, self.target_rot_base, *self._kargs)

    def leave_compiled(self) -> None:
        """After compiled ticks that all committed: the scalars back into the attributes."""
        c = self.controller
        tank_j, self._force_peak_sq, self._last_contact_s, touching, in_contact = self._kscal.tolist()
        self.tank.energy_j = tank_j
        self.touching, self.in_contact = touching > 0.5, in_contact > 0.5
        c.reading_ok = c._dynamics_ok = c._have_mass_good = True

    @property
    def compiled_torque_nm(self) -> np.ndarray:
        """The last compiled tick's joint torques (its buffer: valid until the next tick)."""
        return self._ktau

    def _new_tank(self) -> imp.EnergyTank:
        c = self.config
        return imp.EnergyTank(c.tank_initial_j, c.tank_max_j, c.tank_min_j, c.tank_efficiency)

    # --- episode and env-step rate ---------------------------------------------------------

    def reset(self, state: RobotState, make_input: Callable[[], CoachInput]) -> None:
        """Start an episode at ``state``: hold the current pose, seed gains from the fallback coach."""
        self.controller.reset(state)
        self.target_pos_base_m = state.tcp_pos_base_m.copy()
        self.target_rot_base = state.tcp_rot_base.copy()
        self.target.reset(state.tcp_pos_base_m, state.tcp_rot_base)
        self.approach.reset()
        self.touching = False
        self._target_twist[:] = 0.0
        self.commanded_motion_m = np.zeros(3)
        self.runner.reset(make_input)  # the coach may prepare for this episode's instruction
        self.clamp_events = 0
        first = self.runner.fallback.advise(make_input()) if self.runner.fallback else None
        self.advice = first
        self.using_fallback = True
        k0 = first.stiffness_n_per_m if first is not None else np.full(3, self.impedance_range.max_n_per_m)
        self._k_coach = self._clamp(k0)
        self._k_filter.reset(self._k_coach)
        self.alpha = np.ones(3)
        self.k_final = self._k_coach.copy()
        self.tank = self._new_tank()
        self._force_peak[:] = 0.0
        self._force_peak_sq = 0.0
        self._force_lp[:] = 0.0
        self.in_contact = False
        self._last_contact_s = -np.inf
        self._ksynced = False  # the compiled tick's buffers take the values set here

    def set_action(self, state: RobotState, action: np.ndarray) -> None:
        """One action row -> Cartesian target relative to the current TCP pose (robosuite OSC convention)."""
        self.commanded_motion_m, delta_rotvec_rad = row_deltas(action)
        self.gripper = float(np.clip(action[6], -1.0, 1.0))
        # the coach off the safety path: its silence counts as "may be about to touch"
        guarded = self.using_fallback or self.advice is None or self.phase is Phase.APPROACHING
        self.approach.set_row(self.commanded_motion_m, self.config.control_period_s, guarded)
        if self.config.motion.enabled:
            self.target.set_row(
                state.tcp_pos_base_m, state.tcp_rot_base, self.commanded_motion_m, delta_rotvec_rad
            )
            return
        self.target_pos_base_m, self.target_rot_base = deltas_to_target(
            state.tcp_pos_base_m, state.tcp_rot_base, self.commanded_motion_m, delta_rotvec_rad
        )
        self._row_twist[:3] = self.commanded_motion_m / self.config.control_period_s

    def _with_force_peak(self, make_input: Callable[[], CoachInput]) -> Callable[[], CoachInput]:
        def build() -> CoachInput:
            inp = make_input()
            inp.extra["force_peak_n"] = self._force_peak.copy()
            self._force_peak[:] = 0.0
            self._force_peak_sq = 0.0
            return inp

        return build

    def on_env_step(self, time_s: float, make_input: Callable[[], CoachInput]) -> None:
        """Collect finished coach replies, schedule the next request, pick the advice to follow."""
        make_input = self._with_force_peak(make_input)
        self.runner.poll(time_s)
        self.runner.maybe_request(time_s, make_input)
        advice, fallback = self.runner.current(time_s, make_input)
        if advice is not None and advice is not self.advice:
            self.advice = advice
            self.using_fallback = fallback
            self._k_coach = self._clamp(advice.stiffness_n_per_m)

    def _clamp(self, k: np.ndarray) -> np.ndarray:
        out, clamped = self.config.limits.clamp(k)
        if clamped:
            if self.clamp_events == 0:
                log.warning("coach stiffness %s N/m outside the hardware range; clamped to %s", k, out)
            self.clamp_events += 1
        return out

    @property
    def coach_stiffness_n_per_m(self) -> np.ndarray:
        """The coach's advice as applied: clamped to the hardware range."""
        return self._k_coach

    @property
    def filtered_stiffness_n_per_m(self) -> np.ndarray:
        """After the gain filter, before alpha, the bandwidth scale and the tank."""
        return self._k_filter.value

    def proximity_directions(self, state: RobotState) -> np.ndarray | None:
        """Where the approach limiter wants proximity readings now: (k, 3) unit directions in the
        base frame, or None.

        The owner of the sensor (the protocol loop, a robot's camera thread) reads the gap along
        each and hands them back with ``set_proximity``; the tick never waits for a reading.
        """
        cfg = self.config.approach
        if not (cfg.enabled and cfg.gate == "proximity"):  # no sensor reading asked: skip J dq
            return None
        return self.approach.proximity_directions(state.jac_base[:3] @ state.dq_rad_per_s, state.time_s)

    def set_proximity(self, gaps_m: np.ndarray, directions: np.ndarray, time_s: float) -> None:
        """Proximity readings: gaps [m] to the next surface along unit ``directions`` (k, 3), base frame."""
        self.approach.set_proximity(gaps_m, directions, time_s)

    @property
    def phase(self) -> Phase | None:
        return None if self.advice is None else self.advice.phase

    # --- the 1 kHz tick ------------------------------------------------------------------------

    def tick(self, state: RobotState) -> np.ndarray:
        """Joint torques for this physics tick. Pure computation: no I/O, no locks, no waiting.

        The compiled kernel (``kernels.adaptor_tick``) where ``compiled``; the reference
        (``tick_reference``) on the ticks it declines (a fault, a pending posture target). The
        compiled tick returns its own buffer: copy the torque to keep it past the next tick."""
        if self.compiled and not self.controller._q_nominal_pending:
            tau = self._tick_compiled(state)
            if tau is not None:
                return tau
            self._ksynced = False  # the reference tick reassigns what the kernel updates in place
        return self.tick_reference(state)

    def tick_reference(self, state: RobotState) -> np.ndarray:
        """``tick`` in readable numpy: the definition the compiled kernel is held to."""
        cfg = self.config
        f = state.wrench_base_n
        if abs(f[0]) + abs(f[1]) + abs(f[2]) < 1e9:  # skip non-finite samples (NaN compares False)
            lp = self._force_lp
            lp += self._force_lp_coef * (f[:3] - lp)
            f_sq = lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]
            if f_sq > self._force_peak_sq:
                self._force_peak_sq = f_sq
                self._force_peak[:] = lp
        a_raw = imp.alpha_force(
            state.wrench_base_n[:3],
            self._soft_threshold_n,
            cfg.force_limit_n,
            cfg.alpha_min,
            cfg.alpha_mode,
        )
        # Drop at once (safety), recover smoothly (no chattering between force and stiffness).
        self.alpha = np.minimum(a_raw, self.alpha + self._alpha_recover * (a_raw - self.alpha))
        if cfg.fast_gain_decrease:
            k_filt = self._k_filter.step_fast_down(self._k_coach)
        else:
            k_filt = self._k_filter.step(self._k_coach)
        m_eff = self.controller.prepare(state)
        self.m_eff = m_eff
        self.touching = float(self._force_lp @ self._force_lp) > cfg.contact_onset_force_n**2
        if self.touching and math.isfinite(state.time_s):  # a NaN/inf clock would stick in the hold
            self._last_contact_s = state.time_s
        self.in_contact = state.time_s - self._last_contact_s <= cfg.contact_hold_s
        ref_mass = None if (self.in_contact and not cfg.scale_in_contact) else cfg.reference_mass_kg
        scale = imp.bandwidth_scale(m_eff[:3], ref_mass, cfg.max_stiffness_scale)
        k_scaled = k_filt if scale is None else k_filt * scale
        k_prop = np.maximum(k_scaled * self.alpha, cfg.limits.stiffness_min_n_per_m)
        if cfg.energy_tank:
            k_prop = self.tank.guard(self.controller.last_error[:3], self.k_final, k_prop)
        self.k_final = k_prop
        mass = m_eff[:3] if cfg.fixed_effective_mass_kg is None else cfg.fixed_effective_mass_kg
        g = self.gains
        g.stiffness_n_per_m = k_prop
        g.damping_ns_per_m = imp.critical_damping(k_prop, mass, cfg.zeta)
        rot_max = cfg.limits.rot_stiffness_max_nm_per_rad
        by_inertia = self._rot_mode == "inertia"
        if self._rot_mode == "translation":
            # the rotational clamp scales with the translational one (bandwidth, not hardware, on a
            # sim arm whose inertia is scaled)
            k_o = imp.orientation_stiffness(k_prop, cfg.orientation_ratio)
            rot_max = rot_max if scale is None else rot_max * scale
        else:
            # K_o from the unscaled K; "inertia": scaled by the wrist's own inertia (out of contact)
            k_o = imp.orientation_stiffness(
                k_prop if scale is None else k_prop / scale, cfg.orientation_ratio
            )
            if by_inertia and ref_mass is not None:
                rot_scale = imp.bandwidth_scale(m_eff[3:], self._ref_inertia_kg_m2, cfg.max_rotation_scale)
                k_o = k_o * rot_scale
                rot_max = rot_max * rot_scale
        g.rot_stiffness_nm_per_rad = np.clip(k_o, cfg.limits.rot_stiffness_min_nm_per_rad, rot_max)
        if by_inertia or cfg.orientation_damping == "lambda":
            g.rot_damping_nms_per_rad = imp.orientation_damping_from_inertia(
                g.rot_stiffness_nm_per_rad,
                m_eff[3:],
                cfg.physics_period_s,
                zeta=self._rot_zeta,
                max_ratio=cfg.orientation_damping_max_ratio,
            )
        else:
            g.rot_damping_nms_per_rad = imp.orientation_damping(g.rot_stiffness_nm_per_rad, self._rot_zeta)
            if cfg.orientation_damping == "unit_capped":
                cap = imp.rotational_damping_cap(
                    m_eff[3:], cfg.physics_period_s, cfg.orientation_damping_max_ratio
                )
                np.minimum(g.rot_damping_nms_per_rad, cap, out=g.rot_damping_nms_per_rad)
        twist = None
        # A NaN/inf position or a rotation with entries beyond 1 (its products overflow to NaN) must
        # not enter the integrated target: clipping keeps a NaN, so it would stay after the reading
        # recovers (a finite absurd position is clipped back next tick). The target holds then.
        if (
            cfg.motion.enabled
            and np.isfinite(state.tcp_pos_base_m).all()
            and np.abs(state.tcp_rot_base).max() <= 1.0 + ROTATION_TOLERANCE  # NaN fails too
        ):
            tgt = self.target
            tgt.tick(state.tcp_pos_base_m, state.tcp_rot_base, self.in_contact, k_prop)
            self.target_pos_base_m = tgt.pos_m
            self.target_rot_base = tgt.rot
            if cfg.motion.feedforward:
                self._target_twist[:3] = tgt.vel_m_per_s
                self._target_twist[3:] = tgt.ang_vel_rad_per_s
                twist = self._target_twist
        elif cfg.row_feedforward and not cfg.motion.enabled and not self.in_contact:
            twist = self._row_twist
        extra = None
        target = self.target_pos_base_m
        if cfg.approach.enabled:
            lim = self.approach
            # Lambda_p (a 3x3 inverse) only on ticks where the limiter may brake
            lam = (
                self.controller.translational_inertia(state)
                if lim.could_brake(self.touching, self.in_contact, state.time_s)
                else None
            )
            # A NaN/inf reading gives a NaN speed (no brake; the controller refuses the reading):
            # numpy's warning for it must not become an exception under -W error.
            with np.errstate(invalid="ignore", over="ignore"):
                brake = lim.tick(
                    state.jac_base[:3] @ state.dq_rad_per_s,
                    self._force_lp,
                    self.touching,
                    self.in_contact,
                    lam,
                    cfg.contact_stiffness_n_per_m or 0.0,
                    state.time_s,
                )
                target = lim.cap_target(target, state.tcp_pos_base_m, k_prop, self._guarded_target)
            if brake.any():
                self._brake_wrench[:3] = brake
                extra = self._brake_wrench
        tau = self.controller.compute(state, target, self.target_rot_base, g, twist, extra)
        if cfg.energy_tank:
            v = self.controller.last_twist[:3]
            if twist is not None:
                v = v - twist[:3]
            self.tank.refill(float(np.sum(g.damping_ns_per_m * v * v)), cfg.physics_period_s)
        return tau


# ``Adaptor.fusable``: the tick a compiled loop may stand in for (not a subclass's or a wrapper's)
_ADAPTOR_TICK = Adaptor.tick
