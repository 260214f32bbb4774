#!/usr/bin/env python
"""First-touch impacts: the wrist force peak against the speed and effective mass at the touch.

Runs episodes of one task and stage with the physics-rate wrench, TCP velocity and Lambda logged
at every tick; a first touch is the wrench rising above 5 N after at least 100 ms below 1 N. For
each it prints the TCP speed 3 ticks before, m_eff = u^T Lambda u along that velocity, the peak
|F| (largest axis) within 30 ms and the ticks above 30 N, then fits ISO/TS 15066's transient
contact model F_peak = v sqrt(k m) for k (median of F^2 / (v^2 m)) and the speed at which a touch
stays under 30 N on this backend.

    .venv/bin/python scripts/first_touch.py R2 adaptor 0-4 [severity]
"""

from __future__ import annotations

import math
import sys

import numpy as np

from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.evaluation.runner import make_coach, make_env
from compliantvla.impedance import operational_space_inertia
from compliantvla.policies.factory import PolicySpec, make_policy


class _Logged:
    """The env, with the wrench, TCP velocity and Lambda logged at every adaptor tick."""

    def __init__(self, env) -> None:
        self._env = env
        self.rows: list[tuple] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def tick(self) -> None:
        s = self._env.robot_state()
        v = s.jac_base[:3] @ s.dq_rad_per_s
        lam = operational_space_inertia(s.jac_base[:3], s.mass_matrix)
        self.rows.append((s.time_s, s.wrench_base_n[:3].copy(), v, lam))
        self._env.tick()


def touches(rows: list[tuple]) -> list[tuple[float, float, float, int]]:
    """(speed, m_eff, peak |F|, ticks > 30 N) for every first touch in one episode's log."""
    out = []
    f = np.array([np.max(np.abs(r[1])) for r in rows])
    quiet = 0
    for i in range(len(f)):
        if f[i] < 1.0:
            quiet += 1
            continue
        if f[i] > 5.0 and quiet > 100 and i >= 3:
            v = rows[i - 3][2]
            speed = float(np.linalg.norm(v))
            if speed > 1e-3:
                u = v / speed
                m = float(u @ rows[i - 3][3] @ u)
                win = f[max(0, i - 5) : i + 30]
                out.append((speed, m, float(win.max()), int((win > 30.0).sum())))
        quiet = 0
    return out


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__)
        return 2
    task, stage, seeds = argv[0], argv[1], argv[2]
    sev = float(argv[3]) if len(argv) > 3 else 1.0
    lo, hi = (int(x) for x in seeds.split("-"))
    env = make_env(task)
    found = []
    for seed in range(lo, hi + 1):
        logged = _Logged(env)
        policy = make_policy(PolicySpec(), task, sev, env)
        run_episode(logged, policy, stage, seed, make_coach("offline", task, seed), ProtocolConfig())
        for t in touches(logged.rows):
            found.append(t)
            print(
                f"seed {seed}: v {t[0] * 100:5.1f} cm/s  m_eff {t[1]:5.1f} kg  "
                f"peak {t[2]:6.1f} N  >30 N {t[3]} ticks"
            )
    env.close()
    if not found:
        print("no first touches found")
        return 1
    k = float(np.median([p * p / (v * v * m) for v, m, p, _ in found]))
    m_med = float(np.median([m for _, m, _, _ in found]))
    v30 = 30.0 / math.sqrt(k * m_med)
    print(
        f"{task}: {len(found)} touches, k_contact = median F^2/(v^2 m) = {k:.3g} N/m; "
        f"at the median m_eff {m_med:.1f} kg a touch stays under 30 N below {v30 * 100:.1f} cm/s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
