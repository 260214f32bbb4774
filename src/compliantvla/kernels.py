"""Compiled kernels of the 1 kHz path (numba, ``cache=True``), each beside the reference it mirrors.

The readable references stay where they are and stay the definition: ``Adaptor.tick_reference``
(the gains, then ``ImpedanceController.prepare`` / ``compute``: Lambda, the law, the null space, the
limits) and the MuJoCo scenes' ``robot_state_reference``. What is here does the same arithmetic in
one compiled call per tick, because numpy spends ~1 us per call on 3- to 7-element arrays and the
reference tick makes ~100 of them: more than the MuJoCo step it drives (docs/performance.md).
``tests/test_kernels.py`` holds each kernel to its reference within 1e-9 on random states, singular
and near-singular Jacobians included (more only where the solve is worse conditioned than a
Panda's: its ``_tolerance``).

- ``adaptor_tick``: the adaptor's whole tick where its configuration is the one every task runs
  (``AdaptorConfig.motion`` and ``.approach`` off; ``compiled_tick_supported``). It commits nothing
  unless the tick is a normal one: a reading the controller would fault on, a mass matrix its solve
  rejects or a non-finite law output return a non-zero status, and the caller runs the reference
  tick on the same state (which counts and answers the fault).
- ``scene_state``: the copies and the wrist-wrench arithmetic of ``FrankaScene.robot_state`` after
  MuJoCo's own ``mj_jacSite`` / ``mj_fullM``.

Which path runs: ``kernel_mode()``, from ``COMPLIANTVLA_KERNELS`` (``auto``, the default: compiled
where numba is installed, the ``fast`` extra; ``reference``: the readable path; ``compiled``: numba
or a clear error). The first compiled call of a new install compiles (~30 s on 2 cores) and caches
the machine code next to this file (``__pycache__``; numba falls back to a user cache directory
where that is not writable); later processes load it in ~0.7 s (``warm_up``).
"""

from __future__ import annotations

import math
import os

import numpy as np

try:  # the `fast` extra
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None
    HAVE_NUMBA = False

__all__ = [
    "HAVE_NUMBA",
    "KERNELS_ENV",
    "KERNEL_MODES",
    "SCRATCH_SIZE",
    "STATUS_BAD_MASS",
    "STATUS_BAD_READING",
    "STATUS_BAD_TORQUE",
    "STATUS_OK",
    "adaptor_tick",
    "compiled_tick_supported",
    "fused_ticks",
    "kernel_mode",
    "monitor_update",
    "mujoco_entry_points",
    "scene_state",
    "use_compiled",
    "warm_up",
]

KERNELS_ENV = "COMPLIANTVLA_KERNELS"
KERNEL_MODES = ("auto", "compiled", "reference")

# adaptor_tick's status: OK means the tick ran and committed; anything else committed nothing
STATUS_OK = 0
STATUS_BAD_MASS = 1  # prepare's solve failed or Lambda is out of bounds (the reference's fallback)
STATUS_BAD_READING = 2  # an input outside the controller's bounds (the reference counts the fault)
STATUS_BAD_TORQUE = 3  # the law's output is not finite (the reference's backstop)

# indices into adaptor_tick's parameter vector (``adaptor_params`` fills it)
(
    P_FORCE_LP_COEF,
    P_SOFT_N,
    P_LIMIT_N,
    P_ALPHA_MIN,
    P_ALPHA_NORM,
    P_ALPHA_RECOVER,
    P_FILTER_COEF,
    P_FAST_DOWN,
    P_ONSET_SQ,
    P_HOLD_S,
    P_REF_MASS,
    P_SCALE_IN_CONTACT,
    P_MAX_SCALE,
    P_K_MIN,
    P_TANK,
    P_TANK_MIN_J,
    P_TANK_MAX_J,
    P_TANK_EFF,
    P_FIXED_MASS,
    P_ZETA,
    P_ROT_K_MIN,
    P_ROT_K_MAX,
    P_ROT_MODE,
    P_ORIENTATION_RATIO,
    P_REF_INERTIA,
    P_MAX_ROT_SCALE,
    P_ROT_DAMPING_MODE,
    P_PERIOD_S,
    P_ROT_ZETA,
    P_ROT_MAX_RATIO,
    P_MIN_INERTIA,
    P_MAX_INERTIA,
    P_MAX_MASS_TRACE,
    P_REG,
    P_NS_K,
    P_NS_D,
    P_NS_DAMP_NULL,
    P_MAX_POS_ERR,
    P_MAX_ORI_ERR,
    P_RATE_LIMIT,
    N_PARAMS,
) = range(41)
ROT_DAMPING_MODES = {"unit": 0, "unit_capped": 1, "lambda": 2}
# P_ROT_MODE: how the orientation gains follow the reference mass (formats.ROTATION_SCALE_MODES)
ROT_SCALE_MODES = {"translation": 0, "inertia": 1, "none": 2}

# the scalars adaptor_tick reads and writes (``scal``)
# (this order: Adaptor.enter_compiled / leave_compiled move them as one slice)
S_TANK_J, S_PEAK_SQ, S_LAST_CONTACT_S, S_TOUCHING, S_IN_CONTACT, N_SCALARS = range(6)


def kernel_mode() -> str:
    """``COMPLIANTVLA_KERNELS`` (``auto`` when unset); a ValueError naming the choices otherwise."""
    mode = os.environ.get(KERNELS_ENV, "auto").strip().lower() or "auto"
    if mode not in KERNEL_MODES:
        raise ValueError(f"{KERNELS_ENV}={mode!r}: expected one of {', '.join(KERNEL_MODES)}")
    return mode


def use_compiled() -> bool:
    """Whether the 1 kHz path runs the compiled kernels (``kernel_mode``); ``compiled`` without
    numba is an ImportError naming the extra."""
    mode = kernel_mode()
    if mode == "compiled" and not HAVE_NUMBA:
        raise ImportError(f"{KERNELS_ENV}=compiled needs numba: pip install -e '.[fast]'")
    return mode != "reference" and HAVE_NUMBA


def _njit(fn):
    # The GIL is kept (no nogil): a kernel takes microseconds, and a robot's 1 kHz thread that let
    # go of it mid-tick waited up to the 5 ms switch interval to get it back from a busy camera or
    # env-step thread (HIL with simulated cameras: loop period p50 5 ms). No fastmath: the
    # arithmetic is IEEE's, as numpy's is (the agreement tests rely on it).
    return numba.njit(cache=True, fastmath=False)(fn) if HAVE_NUMBA else fn


def _njit_inline(fn):
    # helpers inlined into the two kernels: no cache entries of their own to load at start-up
    return numba.njit(inline="always", fastmath=False)(fn) if HAVE_NUMBA else fn


def none_as_nan(x: float | None) -> float:
    """A parameter that may be None, as the kernels read it (NaN: None)."""
    return math.nan if x is None else float(x)


def compiled_tick_supported(config) -> bool:
    """Whether ``adaptor_tick`` covers an ``AdaptorConfig``: the equilibrium target and the approach
    limiter (both opt-in experiments) run the reference tick."""
    return (
        not config.motion.enabled
        and not config.approach.enabled
        and not config.row_feedforward
        and config.orientation_damping in (ROT_DAMPING_MODES)
    )


# --- small dense linear algebra (7x7 and 6x6: below the size where LAPACK's blocking pays) -------


@_njit_inline
def _lu_solve(a: np.ndarray, b: np.ndarray, out: np.ndarray, work: np.ndarray, perm: np.ndarray) -> bool:
    """out = a^-1 b by LU with partial pivoting (LAPACK's gesv for small n); False where a pivot is
    exactly zero (numpy's LinAlgError). ``work`` (n, n), ``perm`` (n,) int scratch."""
    n = a.shape[0]
    m = b.shape[1]
    for i in range(n):
        perm[i] = i
        for j in range(n):
            work[i, j] = a[i, j]
    for k in range(n):
        p = k
        best = abs(work[k, k])
        for i in range(k + 1, n):
            v = abs(work[i, k])
            if v > best:  # NaN never wins, as in LAPACK's idamax on finite data
                best = v
                p = i
        if work[p, k] == 0.0:
            return False
        if p != k:
            for j in range(n):
                t = work[k, j]
                work[k, j] = work[p, j]
                work[p, j] = t
            t2 = perm[k]
            perm[k] = perm[p]
            perm[p] = t2
        piv = work[k, k]
        for i in range(k + 1, n):
            f = work[i, k] / piv
            work[i, k] = f
            for j in range(k + 1, n):
                work[i, j] -= f * work[k, j]
    for c in range(m):
        for i in range(n):  # forward: L y = P b
            s = b[perm[i], c]
            for j in range(i):
                s -= work[i, j] * out[j, c]
            out[i, c] = s
        for i in range(n - 1, -1, -1):  # back: U x = y
            s = out[i, c]
            for j in range(i + 1, n):
                s -= work[i, j] * out[j, c]
            out[i, c] = s / work[i, i]
    return True


@_njit_inline
def _orientation_error(rd: np.ndarray, r: np.ndarray, out: np.ndarray) -> None:
    """``rotations.orientation_error(rd, r)`` into ``out``: quat_log(mat_to_quat(rd r^T))."""
    m00 = rd[0, 0] * r[0, 0] + rd[0, 1] * r[0, 1] + rd[0, 2] * r[0, 2]
    m01 = rd[0, 0] * r[1, 0] + rd[0, 1] * r[1, 1] + rd[0, 2] * r[1, 2]
    m02 = rd[0, 0] * r[2, 0] + rd[0, 1] * r[2, 1] + rd[0, 2] * r[2, 2]
    m10 = rd[1, 0] * r[0, 0] + rd[1, 1] * r[0, 1] + rd[1, 2] * r[0, 2]
    m11 = rd[1, 0] * r[1, 0] + rd[1, 1] * r[1, 1] + rd[1, 2] * r[1, 2]
    m12 = rd[1, 0] * r[2, 0] + rd[1, 1] * r[2, 1] + rd[1, 2] * r[2, 2]
    m20 = rd[2, 0] * r[0, 0] + rd[2, 1] * r[0, 1] + rd[2, 2] * r[0, 2]
    m21 = rd[2, 0] * r[1, 0] + rd[2, 1] * r[1, 1] + rd[2, 2] * r[1, 2]
    m22 = rd[2, 0] * r[2, 0] + rd[2, 1] * r[2, 1] + rd[2, 2] * r[2, 2]
    tr = m00 + m11 + m22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    if w < 0:  # mat_to_quat's w >= 0 (quat_log's own flip then never fires)
        w, x, y, z = -w, -x, -y, -z
    sv = math.sqrt(x * x + y * y + z * z)
    if sv < 1e-12:
        out[0], out[1], out[2] = 2.0 * x, 2.0 * y, 2.0 * z
        return
    f = 2.0 * math.atan2(sv, w)
    out[0], out[1], out[2] = f * x / sv, f * y / sv, f * z / sv


# --- the adaptor's tick ---------------------------------------------------------------------------

# adaptor_tick's scratch: 9 blocks of at most 16 x 7 floats, carved as views (no allocation per tick)
SCRATCH_BLOCK = 16 * 7
SCRATCH_SIZE = 9 * SCRATCH_BLOCK


@_njit_inline
def _in_bounds(x: np.ndarray, centre: np.ndarray, inv_half: np.ndarray, start: int) -> bool:
    """Every |(x_i - centre) / half| <= 1 from ``start`` of the check buffer (NaN fails)."""
    ok = True
    for i in range(x.size):
        ok &= abs((x[i] - centre[start + i]) * inv_half[start + i]) <= 1.0
    return ok


@_njit_inline
def _take(scratch: np.ndarray, block: int, rows: int, cols: int) -> np.ndarray:
    """Block ``block`` of ``scratch`` as a (rows, cols) view."""
    start = block * SCRATCH_BLOCK
    return scratch[start : start + rows * cols].reshape((rows, cols))


@_njit
def adaptor_tick(
    q: np.ndarray,
    dq: np.ndarray,
    tcp_pos: np.ndarray,
    tcp_rot: np.ndarray,
    jac: np.ndarray,
    mass: np.ndarray,
    coriolis: np.ndarray,
    gravity: np.ndarray,
    wrench: np.ndarray,
    time_s: float,
    k_coach: np.ndarray,
    target_pos: np.ndarray,
    target_rot: np.ndarray,
    p: np.ndarray,
    scal: np.ndarray,
    vec: np.ndarray,
    ctl: np.ndarray,
    check_centre: np.ndarray,
    check_inv_half: np.ndarray,
    minv_jt: np.ndarray,
    lam: np.ndarray,
    mass_good: np.ndarray,
    work: np.ndarray,
    perm: np.ndarray,
    scratch: np.ndarray,
    tau_out: np.ndarray,
) -> int:
    """One adaptor tick (``Adaptor.tick`` with motion and approach off). Returns a ``STATUS_*``.

    Memory, read and written (nothing is written unless the status is ``STATUS_OK``):
    ``scal`` (``S_*``); ``vec`` (9, 3): force low-pass, force peak, alpha, filtered K, K final,
    then the gains K, D, K_o, D_o; ``ctl`` (7, 7): tau_prev, q_nominal, gravity_good, last error
    (6), last twist (6), M_eff (6), torque limits (7); ``minv_jt`` (7, 6), ``lam`` (6, 6), ``mass_good``
    (7, 7). ``work`` (7, 7), ``perm`` (7,) and ``scratch`` (``SCRATCH_SIZE``,) are scratch (the
    tick allocates nothing). ``p``: the parameters (``P_*``).
    """
    n = q.shape[0]
    # -- prepare first: nothing is committed when it fails ------------------------------------
    jt = _take(scratch, 0, n, 6)
    for i in range(n):
        for r in range(6):
            jt[i, r] = jac[r, i]
    mj = _take(scratch, 1, n, 6)
    if not _lu_solve(mass, jt, mj, work, perm):
        return STATUS_BAD_MASS
    li = _take(scratch, 2, 6, 6)
    for r in range(6):
        for c in range(6):
            s = 0.0
            for k in range(n):
                s += jac[r, k] * mj[k, c]
            li[r, c] = s
        li[r, r] += p[P_REG]
    eye = _take(scratch, 3, 6, 6)
    eye[:, :] = 0.0
    for r in range(6):
        eye[r, r] = 1.0
    lam_new = _take(scratch, 4, 6, 6)
    if not _lu_solve(li, eye, lam_new, work, perm):
        return STATUS_BAD_MASS
    ok = True
    for r in range(6):
        v = lam_new[r, r]
        if not (v >= p[P_MIN_INERTIA] and v <= p[P_MAX_INERTIA]):  # NaN fails too
            ok = False
    tr = 0.0
    for i in range(n):
        tr += mass[i, i]
    if not ok or not tr <= p[P_MAX_MASS_TRACE]:
        return STATUS_BAD_MASS

    # -- the controller's input check (ImpedanceController._check), on what the law will use, in
    # its buffer's order; the gains are checked below, once computed
    idx = 0
    bad = False
    for x in (q, dq, tcp_pos, tcp_rot.reshape(-1), jac.reshape(-1), coriolis, gravity, target_pos):
        bad |= not _in_bounds(x, check_centre, check_inv_half, idx)
        idx += x.size
    bad |= not _in_bounds(target_rot.reshape(-1), check_centre, check_inv_half, idx)
    gain_idx = idx + 9
    if bad:
        return STATUS_BAD_READING

    # -- gains (Adaptor.tick), on local copies -------------------------------------------------
    small = _take(scratch, 6, 16, 3)  # the 3-vectors below, local until the commit
    lp, peak, alpha, k_filt, mag = small[0], small[1], small[2], small[3], small[4]
    scale, k_prop, damp, k_o, rot_max, d_o = small[5], small[6], small[7], small[8], small[9], small[10]
    e_o = small[11]
    lp[:] = vec[0]
    peak[:] = vec[1]
    alpha[:] = vec[2]
    k_filt[:] = vec[3]
    k_final_prev = vec[4]
    peak_sq = scal[S_PEAK_SQ]
    if abs(wrench[0]) + abs(wrench[1]) + abs(wrench[2]) < 1e9:
        for i in range(3):
            lp[i] += p[P_FORCE_LP_COEF] * (wrench[i] - lp[i])
        f_sq = lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]
        if f_sq > peak_sq:
            peak_sq = f_sq
            peak[:] = lp
    soft, limit, amin = p[P_SOFT_N], p[P_LIMIT_N], p[P_ALPHA_MIN]
    if p[P_ALPHA_NORM] > 0.5:
        nrm = math.sqrt(wrench[0] * wrench[0] + wrench[1] * wrench[1] + wrench[2] * wrench[2])
        mag[:] = nrm
    else:
        for i in range(3):
            mag[i] = abs(wrench[i])
    for i in range(3):
        m = mag[i] if math.isfinite(mag[i]) else math.inf
        frac = min(max((m - soft) / (limit - soft), 0.0), 1.0)
        a_raw = 1.0 - (1.0 - amin) * frac
        alpha[i] = min(a_raw, alpha[i] + p[P_ALPHA_RECOVER] * (a_raw - alpha[i]))
    fast_down = p[P_FAST_DOWN] > 0.5
    for i in range(3):
        k_filt[i] += p[P_FILTER_COEF] * (k_coach[i] - k_filt[i])
        if fast_down and k_coach[i] < k_filt[i]:
            k_filt[i] = min(k_filt[i], k_coach[i])
    six = _take(scratch, 7, 6, 6)  # the 6-vectors: M_eff, error, twist, wrench, y
    m_eff, err, twist, w, y = six[0], six[1], six[2], six[3], six[4]
    for r in range(6):
        m_eff[r] = lam_new[r, r]
    touching = (lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]) > p[P_ONSET_SQ]
    last_contact = scal[S_LAST_CONTACT_S]
    if touching and math.isfinite(time_s):
        last_contact = time_s
    in_contact = time_s - last_contact <= p[P_HOLD_S]
    ref_mass = p[P_REF_MASS]
    if in_contact and not p[P_SCALE_IN_CONTACT] > 0.5:
        ref_mass = math.nan
    scaled = not math.isnan(ref_mass)
    scale[:] = 1.0
    for i in range(3):
        if scaled:
            scale[i] = min(max(m_eff[i] / ref_mass, 1.0), p[P_MAX_SCALE])
            ks = k_filt[i] * scale[i]
        else:
            ks = k_filt[i]
        k_prop[i] = max(ks * alpha[i], p[P_K_MIN])
    tank_j = scal[S_TANK_J]
    if p[P_TANK] > 0.5:  # EnergyTank.guard on the last tick's error
        for i in range(3):
            dk = k_prop[i] - k_final_prev[i]
            if dk <= 0:
                continue
            e = ctl[3, i]
            cost = 0.5 * (e * e) * dk
            if tank_j - cost >= p[P_TANK_MIN_J]:
                tank_j -= cost
            else:
                k_prop[i] = k_final_prev[i]
    zeta = p[P_ZETA]
    for i in range(3):
        mi = m_eff[i] if math.isnan(p[P_FIXED_MASS]) else p[P_FIXED_MASS]
        damp[i] = 2.0 * zeta * math.sqrt(max(k_prop[i], 0.0) * mi)
    rot_max[:] = p[P_ROT_K_MAX]
    rot_mode = p[P_ROT_MODE]  # ROT_SCALE_MODES
    by_inertia = rot_mode == 1.0
    for i in range(3):
        if rot_mode == 0.0:  # with the translational scale
            k_o[i] = p[P_ORIENTATION_RATIO] * k_prop[i]
            if scaled:
                rot_max[i] = rot_max[i] * scale[i]
        else:  # from the unscaled K; "inertia" scales it by the wrist's own inertia
            k_o[i] = p[P_ORIENTATION_RATIO] * (k_prop[i] / scale[i] if scaled else k_prop[i])
            if by_inertia and scaled:  # the rotational scale uses I_ref whenever the translational one is on
                rs = min(max(m_eff[3 + i] / p[P_REF_INERTIA], 1.0), p[P_MAX_ROT_SCALE])
                k_o[i] = k_o[i] * rs
                rot_max[i] = rot_max[i] * rs
        k_o[i] = min(max(k_o[i], p[P_ROT_K_MIN]), rot_max[i])
    mode = p[P_ROT_DAMPING_MODE]
    rz = p[P_ROT_ZETA]
    for i in range(3):
        inertia = max(m_eff[3 + i], 1e-6)
        cap = p[P_ROT_MAX_RATIO] * max(inertia, 1e-6) / p[P_PERIOD_S]
        if by_inertia or mode == 2.0:
            d_o[i] = min(2.0 * rz * math.sqrt(max(k_o[i], 0.0) * inertia), cap)
        else:
            d_o[i] = 2.0 * rz * math.sqrt(max(k_o[i], 0.0) * 1.0)
            if mode == 1.0:
                d_o[i] = min(d_o[i], cap)

    # -- the gains' check (the last group of _check) -------------------------------------------
    for group in (k_prop, damp, k_o, d_o):
        bad |= not _in_bounds(group, check_centre, check_inv_half, gain_idx)
        gain_idx += 3
    if bad:
        return STATUS_BAD_READING

    # -- the law (ImpedanceController.compute) --------------------------------------------------
    for i in range(3):
        err[i] = target_pos[i] - tcp_pos[i]
    _orientation_error(target_rot, tcp_rot, e_o)
    err[3:] = e_o
    if not math.isnan(p[P_MAX_POS_ERR]):
        for i in range(3):
            err[i] = min(max(err[i], -p[P_MAX_POS_ERR]), p[P_MAX_POS_ERR])
    if not math.isnan(p[P_MAX_ORI_ERR]):
        for i in range(3, 6):
            err[i] = min(max(err[i], -p[P_MAX_ORI_ERR]), p[P_MAX_ORI_ERR])
    for r in range(6):
        s = 0.0
        for i in range(n):
            s += jac[r, i] * dq[i]
        twist[r] = s
    for i in range(3):
        w[i] = k_prop[i] * err[i] + damp[i] * -twist[i]
        w[3 + i] = k_o[i] * err[3 + i] + d_o[i] * -twist[3 + i]
    jbar = _take(scratch, 5, n, 6)
    for i in range(n):
        for c in range(6):
            s = 0.0
            for r in range(6):
                s += mj[i, r] * lam_new[r, c]
            jbar[i, c] = s
    joint = _take(scratch, 8, 2, n)
    tau, ns = joint[0], joint[1]
    for i in range(n):
        s = 0.0
        for r in range(6):
            s += jac[r, i] * w[r]
        tau[i] = s
        if p[P_NS_DAMP_NULL] > 0.5:
            v = 0.0
            for r in range(6):
                v += jbar[i, r] * twist[r]
            dq_ns = dq[i] - v
        else:
            dq_ns = dq[i]
        ns[i] = p[P_NS_K] * (ctl[1, i] - q[i]) - p[P_NS_D] * dq_ns
    for r in range(6):
        s = 0.0
        for i in range(n):
            s += jbar[i, r] * ns[i]
        y[r] = s
    tt = 0.0
    for i in range(n):
        s = 0.0
        for r in range(6):
            s += jac[r, i] * y[r]
        tau[i] = (tau[i] + (ns[i] - s)) + coriolis[i]  # tau_task + tau_ns + c, as the reference
        tt += tau[i] * tau[i]
    if not math.isfinite(tt):
        return STATUS_BAD_TORQUE

    # -- commit ----------------------------------------------------------------------------------
    rl = p[P_RATE_LIMIT]
    for i in range(n):
        step = min(max(tau[i] - ctl[0, i], -rl), rl)
        t = ctl[0, i] + step
        lim = ctl[6, i]
        g = gravity[i]
        t = max(min(t, lim - g), -lim - g)
        ctl[0, i] = t
        ctl[2, i] = g
        tau_out[i] = max(min(t + g, lim), -lim)
    for r in range(6):
        ctl[3, r] = err[r]
        ctl[4, r] = twist[r]
        ctl[5, r] = m_eff[r]
    minv_jt[:, :] = mj
    lam[:, :] = lam_new
    mass_good[:, :] = mass
    vec[0] = lp
    vec[1] = peak
    vec[2] = alpha
    vec[3] = k_filt
    vec[4] = k_prop
    vec[5] = k_prop
    vec[6] = damp
    vec[7] = k_o
    vec[8] = d_o
    if p[P_TANK] > 0.5:  # EnergyTank.refill with the damper's power
        power = damp[0] * twist[0] * twist[0] + damp[1] * twist[1] * twist[1] + damp[2] * twist[2] * twist[2]
        if power > 0 and math.isfinite(power):
            tank_j = min(p[P_TANK_MAX_J], tank_j + p[P_TANK_EFF] * power * p[P_PERIOD_S])
    scal[S_TANK_J] = tank_j
    scal[S_PEAK_SQ] = peak_sq
    scal[S_LAST_CONTACT_S] = last_contact
    scal[S_TOUCHING] = 1.0 if touching else 0.0
    scal[S_IN_CONTACT] = 1.0 if in_contact else 0.0
    return STATUS_OK


# --- the MuJoCo scenes' state read ------------------------------------------------------------------


@_njit
def scene_state(
    qpos: np.ndarray,
    qvel: np.ndarray,
    qfrc_bias: np.ndarray,
    site_xpos: np.ndarray,
    site_xmat: np.ndarray,
    sensordata: np.ndarray,
    subtree_com: np.ndarray,
    jacp: np.ndarray,
    jacr: np.ndarray,
    mfull: np.ndarray,
    ids: np.ndarray,
    weight: np.ndarray,
    out_q: np.ndarray,
    out_dq: np.ndarray,
    out_pos: np.ndarray,
    out_rot: np.ndarray,
    out_jac: np.ndarray,
    out_mass: np.ndarray,
    out_coriolis: np.ndarray,
    out_gravity: np.ndarray,
    out_wrench: np.ndarray,
) -> float:
    """``FrankaScene.robot_state``'s copies and ``_read_wrench`` after mj_jacSite / mj_fullM, into
    the state's arrays; returns the gripper opening [m].

    The MjData arrays are whole (``site_xmat`` (nsite, 9) as MuJoCo stores it); ``ids``: the TCP
    site, the F/T site, the hand body, the force and torque sensors' addresses, the two finger
    joints' qpos addresses. ``weight``: the payload's weight (3,) [N].
    """
    tcp, ft, hand, f_adr, t_adr, fin0, fin1 = ids[0], ids[1], ids[2], ids[3], ids[4], ids[5], ids[6]
    n = out_q.shape[0]
    for i in range(n):
        out_q[i] = qpos[i]
        out_dq[i] = qvel[i]
        out_gravity[i] = qfrc_bias[i]
        out_coriolis[i] = 0.0  # MuJoCo's qfrc_bias holds both; the law adds it once, as gravity
        out_jac[0, i] = jacp[0, i]
        out_jac[1, i] = jacp[1, i]
        out_jac[2, i] = jacp[2, i]
        out_jac[3, i] = jacr[0, i]
        out_jac[4, i] = jacr[1, i]
        out_jac[5, i] = jacr[2, i]
        for j in range(n):
            out_mass[i, j] = mfull[i, j]
    for i in range(3):
        out_pos[i] = site_xpos[tcp, i]
        for j in range(3):
            out_rot[i, j] = site_xmat[tcp, 3 * i + j]
    c0 = subtree_com[hand, 0] - site_xpos[ft, 0]
    c1 = subtree_com[hand, 1] - site_xpos[ft, 1]
    c2 = subtree_com[hand, 2] - site_xpos[ft, 2]
    w0, w1, w2 = weight[0], weight[1], weight[2]
    moment = (c1 * w2 - c2 * w1, c2 * w0 - c0 * w2, c0 * w1 - c1 * w0)  # com_offset x weight
    for i in range(3):  # the sensor frame's readings in the base frame: R s
        r0, r1, r2 = site_xmat[ft, 3 * i], site_xmat[ft, 3 * i + 1], site_xmat[ft, 3 * i + 2]
        f = r0 * sensordata[f_adr] + r1 * sensordata[f_adr + 1] + r2 * sensordata[f_adr + 2]
        t = r0 * sensordata[t_adr] + r1 * sensordata[t_adr + 1] + r2 * sensordata[t_adr + 2]
        out_wrench[i] = -(f + weight[i])
        out_wrench[3 + i] = -(t + moment[i])
    return qpos[fin0] + qpos[fin1]


# --- the force monitor's update (safety.ForceMonitor.update) ---------------------------------------

# ForceMonitor's fields in the array the compiled loop updates (ForceMonitor.to_array / load_array)
(
    M_LIMIT_N,
    M_CONSECUTIVE,
    M_CONTACT_THRESHOLD_N,
    M_SAMPLES,
    M_VIOLATION_SAMPLES,
    M_INVALID_SAMPLES,
    M_RUN_LENGTH,
    M_LONGEST_RUN,
    M_TRIPPED,
    M_TRIPPED_AT,  # -1: not tripped
    M_PEAK_X,
    M_PEAK_Y,
    M_PEAK_Z,
    M_CONTACT_SUM_N,
    M_CONTACT_SAMPLES,
    N_MONITOR,
) = range(16)


@_njit_inline
def monitor_update(mon: np.ndarray, fx: float, fy: float, fz: float) -> None:
    """``ForceMonitor.update`` on its array form (``M_*``): the same comparisons in the same order."""
    fx, fy, fz = abs(fx), abs(fy), abs(fz)
    mon[M_SAMPLES] += 1.0
    if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        mon[M_INVALID_SAMPLES] += 1.0
        mon[M_RUN_LENGTH] = 0.0
        return
    if fx > mon[M_PEAK_X]:
        mon[M_PEAK_X] = fx
    if fy > mon[M_PEAK_Y]:
        mon[M_PEAK_Y] = fy
    if fz > mon[M_PEAK_Z]:
        mon[M_PEAK_Z] = fz
    norm = (fx * fx + fy * fy + fz * fz) ** 0.5
    if norm > mon[M_CONTACT_THRESHOLD_N]:
        mon[M_CONTACT_SUM_N] += norm
        mon[M_CONTACT_SAMPLES] += 1.0
    lim = mon[M_LIMIT_N]
    if fx > lim or fy > lim or fz > lim:
        mon[M_VIOLATION_SAMPLES] += 1.0
        mon[M_RUN_LENGTH] += 1.0
        mon[M_LONGEST_RUN] = max(mon[M_LONGEST_RUN], mon[M_RUN_LENGTH])
        if mon[M_RUN_LENGTH] >= mon[M_CONSECUTIVE] and mon[M_TRIPPED] == 0.0:
            mon[M_TRIPPED] = 1.0
            mon[M_TRIPPED_AT] = mon[M_SAMPLES]
    else:
        mon[M_RUN_LENGTH] = 0.0


# --- MuJoCo's C API from compiled code ---------------------------------------------------------------
# The fused loop below calls libmujoco's mj_step1/2, mj_jacSite and mj_fullM by address (the shared
# library the Python bindings load, opened again by ctypes: the same instance). The addresses are
# arguments, not constants baked into the code, so the kernel's cache stays valid across processes.
# MuJoCo's warnings (a bad qacc resets the data) behave as through the bindings; a fatal mju_error
# inside these calls (an arena too small for the scene) would end the process instead of raising
# mujoco.FatalError: R1/R2 episodes use < 50 kB of the default 14 MB arena (measured).

if HAVE_NUMBA:
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    def _ptr(builder, value):
        return builder.inttoptr(value, ir.IntType(8).as_pointer())

    @intrinsic
    def _call_p2(typingctx, fn, a, b):
        """``void fn(void *a, void *b)``: mj_step1 / mj_step2 (model, data)."""

        def codegen(context, builder, signature, args):
            fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(8).as_pointer()] * 2)
            ptrs = [_ptr(builder, a) for a in args[1:]]
            builder.call(builder.inttoptr(args[0], fnty.as_pointer()), ptrs)
            return context.get_dummy_value()

        return types.void(types.int64, types.int64, types.int64), codegen

    @intrinsic
    def _call_p3(typingctx, fn, a, b, c):
        """``void fn(void *a, void *b, void *c)``: mj_fullM (model, data, dst)."""

        def codegen(context, builder, signature, args):
            fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(8).as_pointer()] * 3)
            ptrs = [_ptr(builder, a) for a in args[1:]]
            builder.call(builder.inttoptr(args[0], fnty.as_pointer()), ptrs)
            return context.get_dummy_value()

        return types.void(types.int64, types.int64, types.int64, types.int64), codegen

    @intrinsic
    def _call_p4i(typingctx, fn, a, b, c, d, i):
        """``void fn(void *a, void *b, void *c, void *d, int i)``: mj_jacSite (m, d, jacp, jacr, site)."""

        def codegen(context, builder, signature, args):
            i8p = ir.IntType(8).as_pointer()
            fnty = ir.FunctionType(ir.VoidType(), [i8p, i8p, i8p, i8p, ir.IntType(32)])
            ptrs = [_ptr(builder, a) for a in args[1:5]]
            site = builder.trunc(args[5], ir.IntType(32))
            builder.call(builder.inttoptr(args[0], fnty.as_pointer()), [*ptrs, site])
            return context.get_dummy_value()

        return types.void(*([types.int64] * 6)), codegen


# ``fused_ticks``' address vector
A_STEP1, A_STEP2, A_JAC_SITE, A_FULL_M, A_MODEL, A_DATA, A_JACP, A_JACR, A_MFULL, N_ADDRESSES = range(10)
_MUJOCO_FUNCTIONS = ("mj_step1", "mj_step2", "mj_jacSite", "mj_fullM")
_entry_points: np.ndarray | bool | None = False  # False: not looked up yet


def mujoco_entry_points() -> np.ndarray | None:
    """Addresses of ``mj_step1``, ``mj_step2``, ``mj_jacSite``, ``mj_fullM`` in the libmujoco the
    bindings loaded (int64 (4,)), or None where it cannot be opened (the per-tick loop runs then)."""
    global _entry_points
    if _entry_points is False:
        _entry_points = _find_entry_points()
    return _entry_points  # type: ignore[return-value]


def _find_entry_points() -> np.ndarray | None:
    import ctypes
    from pathlib import Path

    import mujoco

    here = Path(mujoco.__file__).parent
    # the bindings' own copy, by the name they link (libmujoco.so.X.Y.Z, libmujoco.X.Y.Z.dylib, mujoco.dll)
    names = ("libmujoco.so.*", "libmujoco*.dylib", "mujoco.dll")
    libs = [p for pattern in names for p in sorted(here.glob(pattern))]
    for lib_path in libs:
        try:
            lib = ctypes.CDLL(str(lib_path))
            version = lib.mj_versionString
            version.restype = ctypes.c_char_p
            if version().decode() != mujoco.mj_versionString():
                continue
            return np.array(
                [ctypes.cast(getattr(lib, name), ctypes.c_void_p).value for name in _MUJOCO_FUNCTIONS],
                dtype=np.int64,
            )
        except (OSError, AttributeError):
            continue
    return None


@_njit
def fused_ticks(
    addr: np.ndarray,
    n_ticks: int,
    time_s: float,
    period_s: float,
    gripper_ctrl: float,
    qpos: np.ndarray,
    qvel: np.ndarray,
    qfrc_bias: np.ndarray,
    site_xpos: np.ndarray,
    site_xmat: np.ndarray,
    sensordata: np.ndarray,
    subtree_com: np.ndarray,
    ctrl: np.ndarray,
    jacp: np.ndarray,
    jacr: np.ndarray,
    mfull: np.ndarray,
    ids: np.ndarray,
    weight: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    tcp_pos: np.ndarray,
    tcp_rot: np.ndarray,
    jac: np.ndarray,
    mass: np.ndarray,
    coriolis: np.ndarray,
    gravity: np.ndarray,
    wrench: np.ndarray,
    monitor: np.ndarray,
    k_coach: np.ndarray,
    target_pos: np.ndarray,
    target_rot: np.ndarray,
    p: np.ndarray,
    scal: np.ndarray,
    vec: np.ndarray,
    ctl: np.ndarray,
    check_centre: np.ndarray,
    check_inv_half: np.ndarray,
    minv_jt: np.ndarray,
    lam: np.ndarray,
    mass_good: np.ndarray,
    work: np.ndarray,
    perm: np.ndarray,
    scratch: np.ndarray,
    tau_out: np.ndarray,
    out: np.ndarray,
) -> int:
    """``n_ticks`` of the adaptor stage's physics loop on a MuJoCo scene in one call: per tick the
    state read (mj_jacSite, mj_fullM, ``scene_state``), the 1 kHz monitor (``monitor_update``), the
    adaptor's tick (``adaptor_tick``), the torque and the gripper into ``ctrl``, then mj_step2 and
    mj_step1, as ``EpisodeStepper.step`` does them one Python call at a time.

    Returns the ticks done, ``k``. Fewer than ``n_ticks`` means the adaptor's kernel declined tick
    ``k``: its state is read and judged, nothing else of it is done, and the caller runs the
    reference tick on it. ``out``: [time of the last state read, gripper opening then,
    the declined tick's status]. ``addr``: ``A_*`` (functions, then MjModel, MjData, jacp, jacr, mfull).
    """
    t = time_s
    out[2] = STATUS_OK
    m, d = addr[A_MODEL], addr[A_DATA]
    nq = q.shape[0]
    for k in range(n_ticks):
        _call_p4i(addr[A_JAC_SITE], m, d, addr[A_JACP], addr[A_JACR], ids[0])
        _call_p3(addr[A_FULL_M], m, d, addr[A_MFULL])
        out[1] = scene_state(
            qpos, qvel, qfrc_bias, site_xpos, site_xmat, sensordata, subtree_com, jacp, jacr, mfull,
            ids, weight, q, dq, tcp_pos, tcp_rot, jac, mass, coriolis, gravity, wrench,
        )  # fmt: skip
        out[0] = t
        monitor_update(monitor, wrench[0], wrench[1], wrench[2])
        status = adaptor_tick(
            q, dq, tcp_pos, tcp_rot, jac, mass, coriolis, gravity, wrench, t, k_coach, target_pos,
            target_rot, p, scal, vec, ctl, check_centre, check_inv_half, minv_jt, lam, mass_good,
            work, perm, scratch, tau_out,
        )  # fmt: skip
        if status != STATUS_OK:
            out[2] = status
            return k
        for i in range(nq):
            ctrl[i] = tau_out[i]
        ctrl[nq] = gripper_ctrl
        _call_p2(addr[A_STEP2], m, d)
        _call_p2(addr[A_STEP1], m, d)
        t = t + period_s  # MuJoCo's own d->time += timestep
    return n_ticks


def warm_up() -> None:
    """Load (or, on a new install, compile) both kernels now, in the caller's thread, on dummy
    arguments of the types the tick passes: the first call costs ~0.5 s (~20 s compiling), which
    must not land in a 1 kHz loop (a robot's loop would miss hundreds of cycles). ``Adaptor`` and
    the MuJoCo scenes call it when they choose the compiled path; later calls cost microseconds."""
    n = 7
    z = np.zeros
    eye3 = np.eye(3)
    adaptor_tick(
        z(n), z(n), z(3), eye3, z((6, n)), np.eye(n), z(n), z(n), z(6), 0.0, z(3), z(3), eye3,
        z(N_PARAMS), z(N_SCALARS), z((9, 3)), z((7, n)), z(200), z(200), z((n, 6)), np.eye(6),
        np.eye(n), z((n, n)), z(n, dtype=np.int64), z(SCRATCH_SIZE), z(n),
    )  # fmt: skip
    scene_state(
        z(9), z(9), z(9), z((2, 3)), z((2, 9)), z(6), z((2, 3)), z((3, 9)), z((3, 9)), z((9, 9)),
        np.array([0, 1, 1, 0, 3, 7, 8], dtype=np.int64), z(3),
        z(n), z(n), z(3), z((3, 3)), z((6, n)), z((n, n)), z(n), z(n), z(6),
    )  # fmt: skip
    ctrl = z(n + 1)
    fused_ticks(
        z(N_ADDRESSES, dtype=np.int64), 0, 0.0, 0.001, 0.0, z(9), z(9), z(9), z((2, 3)), z((2, 9)),
        z(6), z((2, 3)), ctrl, z((3, 9)), z((3, 9)), z((9, 9)),
        np.array([0, 1, 1, 0, 3, 7, 8], dtype=np.int64), z(3),
        z(n), z(n), z(3), z((3, 3)), z((6, n)), z((n, n)), z(n), z(n), z(6), z(N_MONITOR),
        z(3), z(3), eye3, z(N_PARAMS), z(N_SCALARS), z((9, 3)), z((7, n)), z(200), z(200),
        z((n, 6)), np.eye(6), np.eye(n), z((n, n)), z(n, dtype=np.int64), z(SCRATCH_SIZE), z(n), z(3),
    )  # fmt: skip
