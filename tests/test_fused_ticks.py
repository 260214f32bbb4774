"""The adaptor stage's ticks in one compiled call (``FrankaScene.run_adaptor_ticks``,
``kernels.fused_ticks``) against the protocol's per-tick loop (one Python call per state read,
monitor update, tick, apply and mj_step): the same episodes to the bit, declined ticks included,
and the loop stays out of the way of what it cannot stand in for."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from compliantvla import kernels
from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.factory import build_coach
from compliantvla.controller import ControllerConfig
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.evaluation.runner import TIMING_KEYS
from compliantvla.policies.scripted.registry import stand_in
from compliantvla.safety import ForceMonitor
from compliantvla.tasks import make_env

pytestmark = pytest.mark.skipif(
    not (kernels.HAVE_NUMBA and kernels.mujoco_entry_points() is not None),
    reason="numba (the `fast` extra) or libmujoco's entry points not available",
)


def _without_timing(value):
    """A record's values with wall-clock figures left out (they differ between any two runs)."""
    if isinstance(value, dict):
        keep = (k for k in value if k not in TIMING_KEYS and "latency" not in k)
        return {k: _without_timing(value[k]) for k in keep}
    if isinstance(value, list):
        return [_without_timing(v) for v in value]
    return value


def _episode(task: str, seed: int, severity: float, fused: bool, config: ProtocolConfig | None = None):
    env = make_env(task, render=False)
    try:
        assert env.fuse_ticks  # numba and the entry points are there (the module's skip)
        env.fuse_ticks = fused
        calls = []
        cls = type(env)
        run = cls.run_adaptor_ticks

        def counted(self, adaptor, monitor, n):
            out = run(self, adaptor, monitor, n)
            calls.append(out[0])
            return out

        cls.run_adaptor_ticks = counted  # the protocol looks it up on the type
        try:
            coach = build_coach("offline", task, seed)
            rec, trace, _ = run_episode(env, stand_in(task, severity), "adaptor", seed, coach, config)
        finally:
            cls.run_adaptor_ticks = run
        return rec, trace, calls
    finally:
        env.close()


def _assert_same(a, b) -> None:
    rec_a, trace_a = a[:2]
    rec_b, trace_b = b[:2]
    assert trace_a.keys() == trace_b.keys()
    for key, x in trace_a.items():
        y = trace_b[key]
        if isinstance(x, np.ndarray) and x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=key)
        elif isinstance(x, np.ndarray):
            assert x.tolist() == y.tolist(), key
        else:
            assert x == y, key
    assert json.dumps(_without_timing(rec_a), default=str) == json.dumps(_without_timing(rec_b), default=str)


@pytest.mark.parametrize(("task", "seed", "severity"), [("R1", 3, 1.0), ("R2", 0, 1.0), ("R2", 5, 0.0)])
def test_fused_episode_is_the_per_tick_episode(task: str, seed: int, severity: float) -> None:
    """Whole episodes, through contact and the 1 kHz verdict: every trace entry and the record
    (outcome, steps, both monitors' counts and peaks, the coach's advice) identical to the bit."""
    fused = _episode(task, seed, severity, True)
    per_tick = _episode(task, seed, severity, False)
    assert fused[2] and all(n == 50 for n in fused[2])  # every env step ran in compiled calls
    assert per_tick[2] and all(n == 0 for n in per_tick[2])
    _assert_same(fused, per_tick)
    assert fused[0]["outcome"] == "success"
    assert fused[0]["steps"] > 150


def test_declined_ticks_run_the_reference_tick_in_both_loops() -> None:
    """A joint speed bound the arm exceeds in free motion: the kernel declines those ticks (a
    plausibility fault), the reference tick counts and answers each; the fused loop hands the rest
    of such a step to the per-tick loop. Same episode either way."""
    cfg = ProtocolConfig(max_env_steps=60)
    slow = ControllerConfig(max_joint_speed_rad_per_s=0.3)
    cfg = replace(cfg, adaptor=replace(cfg.adaptor, controller=slow))
    fused = _episode("R2", 1, 0.0, True, cfg)
    per_tick = _episode("R2", 1, 0.0, False, cfg)
    assert any(0 < n < 50 for n in fused[2])  # some steps were cut short by a declined tick
    _assert_same(fused, per_tick)
    assert fused[0]["controller_faults"]["absurd_input"] > 0


def test_monitor_array_form_updates_as_the_monitor_does() -> None:
    rng = np.random.default_rng(0)
    ref, fast = ForceMonitor(), ForceMonitor()
    a = fast.to_array()
    for i in range(3000):
        f = rng.normal(0.0, 25.0, 3) * (3.0 if i % 400 < 30 else 1.0)
        if i % 97 == 0:
            f[rng.integers(3)] = np.nan
        if i % 211 == 0:
            f[:] = np.inf
        ref.update(f)
        kernels.monitor_update(a, f[0], f[1], f[2])
    fast.load_array(a)
    assert ref.tripped and ref.invalid_samples > 0
    assert fast.summary() == ref.summary()
    assert (fast.run_length, fast.contact_force_sum_n) == (ref.run_length, ref.contact_force_sum_n)
    again = ForceMonitor()
    again.load_array(fast.to_array())
    assert again.summary() == ref.summary()


def test_what_the_fused_loop_does_not_stand_in_for() -> None:
    """A subclass (or a wrapper) of ``Adaptor.tick`` is called at every tick; the approach limiter
    runs the reference tick; the switch off runs the per-tick loop, and a scene subclass that
    overrides a per-tick call starts with it off."""

    class Counting(Adaptor):
        def tick(self, state):
            return super().tick(state)

    assert Adaptor().fusable()
    assert not Counting().fusable()
    limiter = replace(AdaptorConfig().approach, enabled=True)
    assert not Adaptor(config=replace(AdaptorConfig(), approach=limiter)).fusable()
    original = Adaptor.tick
    try:
        Adaptor.tick = lambda self, s: original(self, s)  # the bench's tick timer does this
        assert not Adaptor().fusable()
    finally:
        Adaptor.tick = original
    env = make_env("R2", render=False)
    try:
        env.reset(0)
        env.fuse_ticks = False
        assert env.run_adaptor_ticks(Adaptor(), ForceMonitor(), 50) == (0, None)
        env.fuse_ticks = True
        env.tick = env.tick  # replaced on the instance (a test's logged tick): called every tick
        assert env.run_adaptor_ticks(Adaptor(), ForceMonitor(), 50) == (0, None)
    finally:
        env.close()

    from compliantvla.envs.mujoco.r2_wipe import WipeBoard

    class Noisy(WipeBoard):
        def robot_state(self):
            return super().robot_state()

    noisy = Noisy(render=False)
    try:
        assert not noisy.fuse_ticks
    finally:
        noisy.close()
