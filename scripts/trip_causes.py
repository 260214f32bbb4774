#!/usr/bin/env python
"""What trips the 1 kHz verdict: each run of >= 3 ticks above 30 N, classified by what came before.

Runs adaptor-stage episodes of one task with the wrist force, TCP velocity, gripper command and
finger opening logged at every tick. Every run of 3+ consecutive ticks with an axis above 30 N
(runs closer than 100 ms count as one) is classified by the 100 ms before it:

- ``pressing``: the force was already above 5 N (a contact that grew: pushing, wiping, jamming);
- ``fingers``: a fresh touch while the fingers were closing (opening shrank > 0.5 mm in 50 ms);
- ``arm``: a fresh touch of the moving arm (the TCP speed 3 ticks before is printed).

    .venv/bin/python scripts/trip_causes.py R2 0-4 [severity] [--approach-limit=proximity|command]
        [--motion-target] [--adaptor.KNOB VALUE ...]   (the knobs of `compliantvla eval --help`)
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter

import numpy as np

from compliantvla.config_cli import ConfigError, add_knob_args, explicit_dests, resolve
from compliantvla.evaluation.protocol import run_episode
from compliantvla.evaluation.runner import make_coach, make_env
from compliantvla.formats import APPROACH_GATES
from compliantvla.policies.factory import PolicySpec, make_policy

LIMIT_N = 30.0


class _Logged:
    """The env, with force, TCP velocity, gripper command and opening logged at every tick."""

    def __init__(self, env) -> None:
        self._env = env
        self.rows: list[tuple[float, float, float, float, float]] = []
        self._grip = -1.0

    def __getattr__(self, name):
        return getattr(self._env, name)

    def apply(self, torque_nm: np.ndarray, gripper: float) -> None:
        self._grip = float(gripper)
        self._env.apply(torque_nm, gripper)

    def tick(self) -> None:
        self._env.tick()
        s = self._env.robot_state()
        f = float(np.max(np.abs(s.wrench_base_n[:3])))
        v = float(np.linalg.norm(s.jac_base[:3] @ s.dq_rad_per_s))
        self.rows.append((s.time_s, f, v, self._grip, s.gripper_opening_m))


def trips(rows: list[tuple[float, float, float, float, float]], period_s: float) -> list[tuple]:
    """(time, kind, speed before, peak, ticks above) for every tripping run in one episode."""
    f = np.array([r[1] for r in rows])
    over = f > LIMIT_N
    out: list[tuple] = []
    look = max(1, round(0.1 / period_s))
    half = max(1, round(0.05 / period_s))
    i, last_end = 0, -(10**9)
    while i < len(f):
        if not over[i]:
            i += 1
            continue
        j = i
        while j < len(f) and over[j]:
            j += 1
        if j - i >= 3 and i - last_end > look:
            before = f[max(0, i - look) : i]
            opening = [r[4] for r in rows[max(0, i - half) : i + 1]]
            if before.size and before.max() > 5.0:
                kind = "pressing"
            elif len(opening) > 1 and opening[0] - opening[-1] > 5e-4:
                kind = "fingers"
            else:
                kind = "arm"
            speed = rows[max(0, i - 3)][2]
            out.append((rows[i][0], kind, speed, float(f[i:j].max()), j - i))
        if j - i >= 3:
            last_end = j
        i = j
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description="What trips the 1 kHz verdict (see the module docstring).")
    p.add_argument("task")
    p.add_argument("seeds", help="FIRST-LAST")
    p.add_argument("severity", nargs="?", type=float, default=1.0)
    # the eval CLI's shorthands, by their dests (config_cli.SHORTHANDS)
    p.add_argument("--approach-limit", nargs="?", const="command", default=None, choices=APPROACH_GATES)
    p.add_argument("--motion-target", action="store_true")
    add_knob_args(p)  # every --adaptor.* knob, as `compliantvla eval` takes it
    args = p.parse_args(argv)
    try:
        cfg = resolve(args, explicit_dests(p, argv)).protocol
    except ConfigError as err:
        print(f"trip_causes.py: {err}", file=sys.stderr)
        return 2
    task, sev = args.task, args.severity
    lo, hi = (int(x) for x in args.seeds.split("-"))
    env = make_env(task)
    kinds: Counter[str] = Counter()
    tripped = 0
    for seed in range(lo, hi + 1):
        logged = _Logged(env)
        policy = make_policy(PolicySpec(), task, sev, env)
        res, _, _ = run_episode(logged, policy, "adaptor", seed, make_coach("offline", task, seed), cfg)
        found = trips(logged.rows, 1.0 / env.task.physics_hz)
        tripped += bool(found)
        if res["outcome"] == "error":
            print(res["reason"][:300])
        print(f"seed {seed}: {res['outcome']:<16} steps {res['steps']:4d}  trips {len(found)}")
        for t, kind, v, peak, n in found:
            kinds[kind] += 1
            print(f"    t {t:6.3f} s  {kind:<8}  v {v * 100:5.1f} cm/s  peak {peak:6.1f} N  {n:3d} ticks")
    env.close()
    print(f"{task} sev {sev:g}: {tripped}/{hi - lo + 1} episodes trip; runs by kind: {dict(kinds)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
