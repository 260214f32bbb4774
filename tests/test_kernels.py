"""The compiled 1 kHz kernels (kernels.py) against the readable references they mirror.

Each test runs two adaptors side by side on the same sequence of states, one on the compiled tick
and one on the reference (``Adaptor.tick_reference``), and holds every output and every piece of
memory to 1e-9 (relative to each array's largest entry; more only where the solve is worse
conditioned than a Panda's ever is, ``_tolerance``): torques, gains, alpha, the tank, the controller's
error, twist, Lambda, Jbar's factor, its fault counts. The states are random, with singular and
near-singular Jacobians, ill-conditioned and broken mass matrices, NaN and huge readings mixed in.
"""

from __future__ import annotations

import copy
import subprocess
import sys
import zlib
from dataclasses import replace

import numpy as np
import pytest

from compliantvla import kernels
from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import CoachInput
from compliantvla.controller import ControllerConfig
from compliantvla.formats import ImpedanceRange, RobotState
from compliantvla.motion import MotionConfig

pytestmark = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba (the `fast` extra) not installed")

RANGE = ImpedanceRange(300.0, 1500.0)


def _input() -> CoachInput:
    return CoachInput(0.0, "wipe", np.zeros(6), np.zeros(3), False, np.zeros(3), RANGE)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _state(rng: np.random.Generator, t_s: float, kind: str = "normal") -> RobotState:
    s = RobotState.zeros(7)
    s.q_rad[:] = rng.uniform(-2.5, 2.5, 7)
    s.dq_rad_per_s[:] = rng.normal(0.0, 0.5, 7)
    s.tcp_pos_base_m[:] = rng.uniform(-0.6, 0.6, 3)
    s.tcp_rot_base[:] = _rotation(rng)
    jac = np.vstack([rng.normal(0.0, 0.3, (3, 7)), rng.uniform(-1.0, 1.0, (3, 7))])
    a = rng.normal(size=(7, 7))
    mass = a @ a.T * 0.3 + np.diag(rng.uniform(0.05, 2.0, 7))
    if kind == "singular_jacobian":  # two rows equal: rank 5 (Lambda at the regularisation's cap)
        jac[2] = jac[0]
    elif kind == "near_singular_jacobian":
        jac[2] = jac[0] + 1e-7 * rng.normal(size=7)
    elif kind == "zero_column":  # a joint that moves nothing at the TCP
        jac[:, 3] = 0.0
    elif kind == "ill_conditioned_mass":
        _, v = np.linalg.eigh(mass)
        mass = (v * np.geomspace(1e-4, 5.0, 7)) @ v.T
    elif kind == "singular_mass":
        mass[:] = 0.0
    elif kind == "nan_mass":
        mass[2, 3] = np.nan
    elif kind == "nan_q":
        s.q_rad[4] = np.nan
    elif kind == "huge_jacobian":
        jac[0, 0] = 1e6
    elif kind == "nan_wrench":
        s.wrench_base_n[1] = np.nan
    s.jac_base[:] = jac
    s.mass_matrix[:] = mass
    s.coriolis_nm[:] = rng.normal(0.0, 0.5, 7)
    s.gravity_nm[:] = rng.normal(0.0, 5.0, 7)
    if kind != "nan_wrench":
        s.wrench_base_n[:] = rng.normal(0.0, 12.0, 6) * (3.0 if rng.uniform() < 0.2 else 1.0)
    s.time_s = t_s
    return s


def _pair(config: AdaptorConfig, rng: np.random.Generator) -> tuple[Adaptor, Adaptor, RobotState]:
    s0 = _state(rng, 0.0)
    fast = Adaptor(None, RANGE, config)
    ref = Adaptor(None, RANGE, config)
    assert fast.compiled, "the compiled tick should cover this config"
    ref.compiled = False
    for a in (fast, ref):
        a.reset(copy.deepcopy(s0), _input)
    return fast, ref, s0


def _tolerance(s: RobotState) -> float:
    """1e-9, or more where the solve is ill-conditioned: two backward-stable solvers (LAPACK's
    blocked LU in numpy, the kernel's unblocked one) round differently by up to about
    eps * cond(M) * cond(J M^-1 J^T) (1e-9 holds up to 1e10; the Panda's M: cond 9-460, its
    Lambda^-1 < 1e7 away from singularities); the readings are the same, not their last digits."""
    try:
        a = s.jac_base @ np.linalg.solve(s.mass_matrix, s.jac_base.T) + 1e-6 * np.eye(6)
        kappa = float(np.linalg.cond(s.mass_matrix) * np.linalg.cond(a))
    except np.linalg.LinAlgError:
        return 1e-9
    return 1e-9 * max(1.0, kappa / 1e10) if np.isfinite(kappa) else 1e-9


def _close(a, b, what: str, tol: float = 1e-9) -> None:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    # normwise: relative to the array's largest entry (a near-singular Lambda holds 5e5 beside 1,
    # whose last digits no algorithm fixes), 1 at least
    finite = b[np.isfinite(b)]
    scale = max(1.0, float(np.abs(finite).max())) if finite.size else 1.0
    err = np.where(np.isnan(a) & np.isnan(b), 0.0, np.abs(a - b) / scale)
    assert np.all(err <= tol), f"{what}: compiled {a} vs reference {b} (relative error {np.nanmax(err):.3g})"


def _compare(
    fast: Adaptor, ref: Adaptor, tau_f: np.ndarray, tau_r: np.ndarray, tick: int, tol: float = 1e-9
) -> None:
    at = f"tick {tick}"
    _close(tau_f, tau_r, f"{at} tau", tol)
    for name in ("alpha", "k_final", "m_eff", "filtered_stiffness_n_per_m", "_force_lp", "_force_peak"):
        _close(getattr(fast, name), getattr(ref, name), f"{at} {name}", tol)
    for name in vars(ref.gains):
        _close(getattr(fast.gains, name), getattr(ref.gains, name), f"{at} gains.{name}", tol)
    _close(fast.tank.energy_j, ref.tank.energy_j, f"{at} tank", tol)
    _close(fast._force_peak_sq, ref._force_peak_sq, f"{at} force peak")
    assert (fast.touching, fast.in_contact) == (ref.touching, ref.in_contact), at
    cf, cr = fast.controller, ref.controller
    for name in (
        "last_error",
        "last_twist",
        "last_lambda",
        "_minv_jt",
        "_tau_prev",
        "_gravity_good",
        "q_nominal",
    ):
        _close(getattr(cf, name), getattr(cr, name), f"{at} controller.{name}", tol)
    assert cf.fault_counts == cr.fault_counts, at
    assert (cf.reading_ok, cf.nonfinite_events, cf.last_fault) == (
        cr.reading_ok,
        cr.nonfinite_events,
        cr.last_fault,
    )


CONFIGS = {
    "default (no task)": AdaptorConfig(),
    "LIBERO-like: reference mass, inertia-scaled rotation": AdaptorConfig(reference_mass_kg=3.0),
    "ManiSkill-like: orientation zeta 2.5": AdaptorConfig(reference_mass_kg=3.5, orientation_zeta=2.5),
    "norm alpha, no tank, no fast decrease": AdaptorConfig(
        alpha_mode="norm", energy_tank=False, fast_gain_decrease=False
    ),
    "unit_capped rotational damping": AdaptorConfig(orientation_damping="unit_capped"),
    "lambda rotational damping, fixed mass": AdaptorConfig(
        orientation_damping="lambda", fixed_effective_mass_kg=2.0
    ),
    "translation-scaled rotation, scale in contact": AdaptorConfig(
        reference_mass_kg=1.0, rotation_scale="translation", scale_in_contact=True
    ),
    "our MuJoCo arm: reference mass, unscaled rotation": AdaptorConfig(
        reference_mass_kg=1.0, rotation_scale="none"
    ),
    # unlimited torque and rate: the law's output is not masked by the limiter
    "no limits, clipped errors": AdaptorConfig(
        controller=ControllerConfig(
            torque_limit_nm=(1e6,) * 7,
            torque_rate_limit_nm_per_tick=1e6,
            max_position_error_m=0.01,
            max_orientation_error_rad=0.05,
            nullspace_damp_null_velocity=False,
        )
    ),
}


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("name", list(CONFIGS))
def test_compiled_tick_matches_the_reference_on_random_states(name: str, seed: int) -> None:
    rng = np.random.default_rng(zlib.crc32(name.encode()) + seed)
    fast, ref, _ = _pair(CONFIGS[name], rng)
    kinds = ["normal"] * 6 + [
        "singular_jacobian",
        "near_singular_jacobian",
        "zero_column",
        "ill_conditioned_mass",
    ]
    for tick in range(400):
        if tick % 50 == 0:  # a new coach advice and a new target, as at an env step
            k = rng.uniform(100.0, 3000.0, 3)
            fast._k_coach, ref._k_coach = k.copy(), k.copy()
            pos, rot = rng.uniform(-0.6, 0.6, 3), _rotation(rng)
            fast.target_pos_base_m, ref.target_pos_base_m = pos.copy(), pos.copy()
            fast.target_rot_base, ref.target_rot_base = rot.copy(), rot.copy()
        s = _state(rng, 0.001 * (tick + 1), kinds[tick % len(kinds)])
        tau_f = fast.tick(copy.deepcopy(s))
        tau_r = ref.tick(copy.deepcopy(s))
        _compare(fast, ref, tau_f, tau_r, tick, _tolerance(s))


@pytest.mark.parametrize(
    "kind", ["singular_mass", "nan_mass", "nan_q", "huge_jacobian", "nan_wrench", "near_singular_jacobian"]
)
def test_faulty_readings_take_the_reference_path_and_agree(kind: str) -> None:
    """A reading the kernel declines runs the reference tick (which counts the fault); the ticks
    after it run compiled again from the memory the reference left."""
    rng = np.random.default_rng(7)
    fast, ref, _ = _pair(AdaptorConfig(), rng)
    for tick in range(60):
        s = _state(rng, 0.001 * (tick + 1), kind if tick in (10, 11, 30) else "normal")
        tau_f = fast.tick(copy.deepcopy(s))
        tau_r = ref.tick(copy.deepcopy(s))
        _compare(fast, ref, tau_f, tau_r, tick)
    if kind not in ("nan_wrench", "near_singular_jacobian"):  # those two are normal ticks
        assert ref.controller.nonfinite_events > 0


def test_the_compiled_tick_declines_what_it_does_not_cover() -> None:
    assert not Adaptor(None, RANGE, AdaptorConfig(motion=MotionConfig(enabled=True))).compiled
    assert not Adaptor(None, RANGE, AdaptorConfig(row_feedforward=True)).compiled
    # invalid alpha parameters: the reference tick raises alpha_force's error, as before
    a = Adaptor(None, RANGE, AdaptorConfig(alpha_min=0.0))
    assert not a.compiled
    a.reset(_state(np.random.default_rng(0), 0.0), _input)
    with pytest.raises(ValueError, match="alpha_min"):
        a.tick(_state(np.random.default_rng(1), 0.001))


def test_reset_between_episodes_keeps_the_two_paths_together() -> None:
    rng = np.random.default_rng(3)
    fast, ref, _ = _pair(replace(AdaptorConfig(), reference_mass_kg=3.0), rng)
    for _ in range(3):
        s0 = _state(rng, 0.0)
        for a in (fast, ref):
            a.reset(copy.deepcopy(s0), _input)
        for tick in range(40):
            s = _state(rng, 0.001 * (tick + 1))
            _compare(fast, ref, fast.tick(copy.deepcopy(s)), ref.tick(copy.deepcopy(s)), tick)


@pytest.mark.parametrize("task", ["R1", "R2"])
def test_scene_state_read_matches_the_reference(task: str) -> None:
    from compliantvla.tasks import make_env

    env = make_env(task, render=False)
    try:
        assert env._compiled_state
        env.reset(0)
        rng = np.random.default_rng(0)
        for i in range(300):
            env.apply(rng.normal(0.0, 8.0, 7), 1.0 if i > 150 else -1.0)
            env.tick()
            got = copy.deepcopy(env.robot_state())
            want = env.robot_state_reference()
            for name, value in vars(want).items():
                _close(getattr(got, name), value, f"{task} tick {i} {name}")
    finally:
        env.close()


def test_kernel_mode_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(kernels.KERNELS_ENV, "reference")
    assert not kernels.use_compiled()
    assert not Adaptor(None, RANGE).compiled
    monkeypatch.setenv(kernels.KERNELS_ENV, "compiled")
    assert kernels.use_compiled()
    monkeypatch.setenv(kernels.KERNELS_ENV, "fastest")
    with pytest.raises(ValueError, match="COMPLIANTVLA_KERNELS='fastest': expected one of auto, compiled"):
        kernels.kernel_mode()


def test_compiled_without_numba_names_the_extra() -> None:
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import os; os.environ['COMPLIANTVLA_KERNELS'] = 'compiled'\n"
        "from compliantvla import kernels\n"
        "assert not kernels.HAVE_NUMBA\n"
        "try:\n    kernels.use_compiled()\nexcept ImportError as e:\n    print(e)\n"
        "os.environ['COMPLIANTVLA_KERNELS'] = 'auto'\n"
        "from compliantvla.adaptor import Adaptor\n"
        "print(Adaptor().compiled)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "COMPLIANTVLA_KERNELS=compiled needs numba: pip install -e '.[fast]'",
        "False",
    ]
