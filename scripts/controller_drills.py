"""Drills for issue 12 item 1: singular M, bad coriolis/gravity at reset or per tick, rate-limiter windup.

Run: OPENBLAS_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python scripts/controller_drills.py
(the "before" column of docs/reliability.md: the same script with the controller.py and adaptor.py
of commit a327a7e on PYTHONPATH)
Uses the R2 scene (WipeBoard) state at reset, frozen (no physics step) where marked, so the
numbers are deterministic.
"""

# ruff: noqa: E501  (one measurement per printed line: long f-strings read better whole)

import copy
import warnings

import numpy as np

from compliantvla.adaptor import Adaptor
from compliantvla.coach.base import CoachInput
from compliantvla.coach.rules import RuleCoach
from compliantvla.controller import FRANKA_TORQUE_LIMIT_NM, Gains, ImpedanceController
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.scripted.registry import stand_in
from compliantvla.rotations import rotvec_to_mat

warnings.simplefilter("ignore")

LIM = np.array(FRANKA_TORQUE_LIMIT_NM)
env = WipeBoard(render=False)
env.reset(0)
base = copy.deepcopy(env.robot_state())
G = Gains(np.full(3, 1500.0), np.full(3, 90.0), np.full(3, 150.0), np.full(3, 17.0))


def st(**kw):
    s = copy.deepcopy(base)
    for k, v in kw.items():
        setattr(s, k, np.asarray(v, dtype=float) if not np.isscalar(v) else v)
    return s


def faults(c):
    return getattr(c, "fault_counts", None), c.nonfinite_events


def step(c, s, tgt=None, rot=None, g=G):
    c.prepare(s)
    return c.compute(
        s, base.tcp_pos_base_m if tgt is None else tgt, base.tcp_rot_base if rot is None else rot, g
    )


print("== 1 singular / rank-deficient M in prepare")
for name, m in [
    ("zeros", np.zeros((7, 7))),
    (
        "rank6 (row/col 6 zero)",
        (lambda a: (a.__setitem__((slice(None), 6), 0), a.__setitem__((6, slice(None)), 0), a)[-1])(
            base.mass_matrix.copy()
        ),
    ),
    ("nan", np.full((7, 7), np.nan)),
    ("indefinite (-M)", -base.mass_matrix),
]:
    c = ImpedanceController()
    c.reset(base)
    try:
        tau = step(c, st(mass_matrix=m))
        print(
            f"  {name}: no exception, tau finite={np.all(np.isfinite(tau))}, max|tau|/limit={np.max(np.abs(tau) / LIM):.3f}, m_eff={c.last_lambda.diagonal()[:3]}, faults={faults(c)}"
        )
    except Exception as e:
        print(f"  {name}: {type(e).__name__}: {e}")

print("== 1b the adaptor tick with a singular M (episode path)")

task = env.task


def mk():
    return CoachInput(
        0.0, task.instruction, np.zeros(6), np.zeros(3), False, np.zeros(3), task.impedance_range
    )


ad = Adaptor(RuleCoach(), task.impedance_range)
ad.reset(base, mk)
try:
    ad.tick(st(mass_matrix=np.zeros((7, 7))))
    print("  adaptor tick: no exception", faults(ad.controller))
except Exception as e:
    print(f"  adaptor tick: {type(e).__name__}: {e}")

print("== 1c singular M after good ticks (the last-good path): 100 good, 1 zero-M, 100 good ticks")
c = ImpedanceController()
c.reset(base)
taus = [step(c, base) for _ in range(100)]
true_meff = c.last_lambda.diagonal().copy()
try:
    taus.append(step(c, st(mass_matrix=np.zeros((7, 7)))))
    taus += [step(c, base) for _ in range(100)]
    taus = np.array(taus)
    print(
        f"  no exception; tau jump at the bad tick {np.max(np.abs(taus[100] - taus[99])):.3g} Nm; m_eff at the bad tick == last good: {np.allclose(c.last_lambda.diagonal(), true_meff)}; faults={faults(c)}"
    )
except Exception as e:
    print(f"  {type(e).__name__}: {e}")

print("== 1d one R2 episode (60 env steps, adaptor) with a singular M on one tick (physics tick 1000)")


class Glitch(WipeBoard):
    n_reads = 0

    def robot_state(self):
        s = super().robot_state()
        Glitch.n_reads += 1
        if Glitch.n_reads == self.glitch_at:
            s.mass_matrix[:] = 0.0
        return s


genv = Glitch(render=False)
genv.glitch_at = 10**9
rec0, _, _ = run_episode(genv, stand_in("R2", 1.0), "adaptor", 0, None, ProtocolConfig(max_env_steps=60))
genv.glitch_at = Glitch.n_reads + 1000
rec, _, _ = run_episode(genv, stand_in("R2", 1.0), "adaptor", 0, None, ProtocolConfig(max_env_steps=60))
print(
    f"  clean: outcome {rec0['outcome']}, steps {rec0['steps']}; glitch: outcome {rec['outcome']}, steps {rec['steps']}, reason {rec.get('reason', '')!r}, controller_nonfinite_events {rec.get('controller_nonfinite_events')}"
)
genv.close()

print("== 2 coriolis at reset, then 200 normal frozen ticks")
for name, val in [("nan", np.nan), ("1e300", 1e300)]:
    c = ImpedanceController()
    bad = np.full(7, val)
    c.reset(st(coriolis_nm=bad))
    taus = np.array([step(c, base) for _ in range(200)])
    nan_ticks = int(np.sum(~np.all(np.isfinite(taus), axis=1)))
    sat_ticks = int(np.sum(np.all(np.abs(taus) >= LIM - 1e-9, axis=1)))
    print(
        f"  coriolis {name}: NaN-torque ticks {nan_ticks}/200, all-joints-saturated ticks {sat_ticks}/200, faults={faults(c)}"
    )

print("== 3 gravity bad on one tick (tick 100 of 200, frozen, holding pose)")
for name, val in [("nan", np.nan), ("1e300", 1e300)]:
    c = ImpedanceController()
    c.reset(base)
    taus = []
    for i in range(200):
        s = st(gravity_nm=np.full(7, val)) if i == 100 else base
        taus.append(step(c, s))
    taus = np.array(taus)
    jump = taus[100] - taus[99]
    print(
        f"  gravity {name}: tick-100 jump per joint [Nm] {np.round(jump, 2)}; max |jump| {np.max(np.abs(jump)):.2f} on joint {np.argmax(np.abs(jump)) + 1};"
        f" saturated joints at tick 100: {int(np.sum(np.abs(taus[100]) >= LIM - 1e-9))}; faults={faults(c)}"
    )
print("  gravity at the base state [Nm]:", np.round(base.gravity_nm, 2))
print("== 3b gravity bad at every tick for 200 ticks (nan)")
c = ImpedanceController()
c.reset(base)
taus = np.array([step(c, st(gravity_nm=np.full(7, np.nan))) for _ in range(200)])
print(f"  finite {np.all(np.isfinite(taus))}, last tau {np.round(taus[-1], 2)}, faults={faults(c)}")

print("== 4 windup: largest target error held N ticks, then reversed (frozen state)")
gmax = Gains(np.full(3, 3000.0), np.full(3, 0.0), np.full(3, 300.0), np.full(3, 0.0))

dp = np.full(3, 0.05)
drv = np.full(3, 0.5)
for hold in (50, 250):
    c = ImpedanceController()
    c.reset(base)
    tp, rp = base.tcp_pos_base_m + dp, rotvec_to_mat(drv) @ base.tcp_rot_base
    tn, rn = base.tcp_pos_base_m - dp, rotvec_to_mat(-drv) @ base.tcp_rot_base
    for _ in range(hold):
        tau = step(c, base, tp, rp, gmax)
    mem = c._tau_prev.copy()
    out_hold = tau.copy()
    sat = np.abs(out_hold) >= LIM - 1e-9
    stuck = np.zeros(7, int)
    free = np.zeros(7, bool)
    for _k in range(400):
        tau = step(c, base, tn, rn, gmax)
        still = sat & ~free & (np.abs(tau - out_hold) < 1e-9)
        stuck += still
        free |= ~still
    print(f"  hold {hold}: limiter memory {np.round(mem, 1)} (limits {LIM.astype(int)})")
    print(
        f"    joints saturated at the end of the hold: {np.flatnonzero(sat) + 1}; ticks the output stays at the limit after reversal: {stuck[sat]}"
    )
    print(
        f"    joint 5: memory {mem[4]:.1f} Nm, stuck {stuck[4]} ticks; worst joint {np.argmax(stuck) + 1}: {stuck.max()} ticks"
    )
env.close()
