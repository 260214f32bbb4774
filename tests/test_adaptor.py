"""The adaptor never waits for its coach: a coach that takes 2 s per reply does not slow the loop."""

import threading
import time

import numpy as np
import pytest

from compliantvla.adaptor import Adaptor, AdaptorConfig
from compliantvla.coach.base import Advice, CoachInput, ImpedanceRange, Phase
from compliantvla.coach.runner import CoachRunner
from compliantvla.envs.mujoco.r2_wipe import WipeBoard
from compliantvla.evaluation.protocol import ProtocolConfig, run_episode
from compliantvla.policies.scripted.registry import stand_in


class SleepyCoach:
    name = "sleepy"
    needs_images = False

    def __init__(self, sleep_s=2.0, k=(444.0, 555.0, 333.0)):
        self.sleep_s = sleep_s
        self.k = np.array(k)
        self.calls = 0

    def advise(self, inp):
        self.calls += 1
        time.sleep(self.sleep_s)
        return Advice(Phase.CONTACT, self.k, 0.15 * self.k, "slow advice", self.name)


class StuckCoach(SleepyCoach):
    """Answers only once ``release`` is set (at most 60 s): slower than any episode of the test,
    however loaded the machine (a fixed 2 s sleep replied within the episode on a busy CI box)."""

    def __init__(self):
        super().__init__()
        self.release = threading.Event()

    def advise(self, inp):
        self.calls += 1
        self.release.wait(60.0)
        return Advice(Phase.CONTACT, self.k, 0.15 * self.k, "slow advice", self.name)


class BrokenCoach:
    name = "broken"
    needs_images = False

    def advise(self, inp):
        raise RuntimeError("model replied nonsense")


def make_input(t=0.0):
    return CoachInput(t, "wipe", np.zeros(6), np.zeros(3), False, np.zeros(3), ImpedanceRange(300, 1500))


@pytest.fixture(scope="module")
def env():
    e = WipeBoard(render=False)
    yield e
    e.close()


def test_slow_coach_does_not_block_the_control_loop(env):
    """Same episode with an instant coach and a coach that never answers within it: equal env-step
    rate, stale advice used. The request timeout is longer than the episode (the default 5 s
    would drop the stuck request and send a second on a machine where the episode takes > 5 s)."""
    cfg = ProtocolConfig(max_env_steps=60, adaptor=AdaptorConfig(coach_timeout_s=120.0))
    rec_fast, _, _ = run_episode(env, stand_in("R2", 1.0), "adaptor", 0, None, cfg)
    slow = StuckCoach()
    t0 = time.perf_counter()
    try:
        rec_slow, trace, _ = run_episode(env, stand_in("R2", 1.0), "adaptor", 0, slow, cfg)
    finally:
        slow.release.set()
    wall = time.perf_counter() - t0
    # 60 env steps = 3 s of sim time; with the coach blocking it would take >= 2 s per query.
    assert wall < max(1.5, 3 * rec_fast["wall_s"])
    assert rec_slow["steps"] == 60
    stats = rec_slow["coach_stats"]
    assert stats["requests"] == 1 and stats["replies"] == 0  # one in flight, never a second
    # the loop ran on the fallback's advice meanwhile (the grace period passed without a reply)
    assert stats["fallback_polls"] > 0
    assert set(trace["phase"]) <= {p.value for p in Phase}


def test_runner_serves_stale_advice_then_the_slow_reply():
    slow = SleepyCoach(0.3)
    runner = CoachRunner(slow, fallback=None, period_s=0.5, timeout_s=5.0, grace_s=10.0, min_latency_s=0.0)
    assert runner.maybe_request(0.0, make_input)
    assert not runner.maybe_request(0.6, make_input)  # at most one in flight
    t0 = time.perf_counter()
    runner.poll(0.1)
    assert time.perf_counter() - t0 < 0.05 and runner.latest is None  # poll never waits
    time.sleep(0.45)
    runner.poll(0.7)
    assert runner.latest is not None and runner.latest.source == "sleepy"
    assert runner.advice_age_s(1.7) == pytest.approx(1.7)
    advice, fallback = runner.current(1.7, make_input)
    assert advice is runner.latest and not fallback


def test_runner_times_out_counts_failures_and_falls_back():
    from compliantvla.coach.rules import RuleCoach

    runner = CoachRunner(
        SleepyCoach(1.0), fallback=RuleCoach(), period_s=0.1, timeout_s=0.1, grace_s=0.5, min_latency_s=0.0
    )
    runner.maybe_request(0.0, make_input)
    time.sleep(0.15)
    runner.poll(0.2)
    assert runner.stats.timeouts == 1
    advice, fallback = runner.current(1.0, make_input)
    assert fallback and advice.source.startswith("fallback:")
    broken = CoachRunner(BrokenCoach(), fallback=RuleCoach(), min_latency_s=0.0)
    broken.maybe_request(0.0, make_input)
    time.sleep(0.05)
    broken.poll(0.1)
    assert broken.stats.failures == {"RuntimeError": 1}


def test_adaptor_gain_pipeline(env):
    """Filtered coach K times alpha, damping from Lambda, clamping of absurd advice."""
    env.reset(0)
    s = env.robot_state()
    ad = Adaptor(SleepyCoach(0.0, k=(1e9, 500.0, 500.0)), ImpedanceRange(300, 1500), AdaptorConfig())
    ad.reset(s, make_input)
    ad.set_action(s, np.zeros(7))
    ad._k_coach = ad._clamp(np.array([1e9, 500.0, 500.0]))
    assert ad.clamp_events == 1 and ad._k_coach[0] == 3000.0
    k_before = ad._k_filter.value.copy()
    ad.tick(s)
    # increases go through the 0.2 s filter, decreases (y, z: 500 below 1020) take effect at once
    assert ad._k_filter.value[0] == pytest.approx(k_before[0] + 0.005 * (3000.0 - k_before[0]))
    assert np.allclose(ad._k_filter.value[1:], 500.0)
    s.wrench_base_n[:3] = [0.0, 0.0, 30.0]  # at the limit on z: alpha_z drops to 0.2 at once
    tau = ad.tick(s)
    assert ad.alpha[2] == pytest.approx(0.2) and ad.alpha[0] == 1.0
    assert ad.k_final[2] == pytest.approx(0.2 * ad._k_filter.value[2])
    m_eff = np.diag(ad.controller.last_lambda)[:3]
    assert np.allclose(ad.gains.damping_ns_per_m, 2 * 0.7 * np.sqrt(ad.k_final * m_eff))
    assert np.allclose(ad.gains.rot_stiffness_nm_per_rad, 0.15 * ad.k_final)
    assert np.all(np.isfinite(tau))


def test_lockstep_delivers_instant_coaches_at_the_same_episode_time():
    class Instantish(SleepyCoach):
        deterministic = True

    fast = Instantish(0.05)  # a loaded machine: the "instant" coach needs 50 ms of wall time
    runner = CoachRunner(fast, fallback=None, min_latency_s=0.05, lockstep_s=0.5)
    runner.maybe_request(0.0, make_input)
    runner.poll(0.05)  # waits (sim paused) for the in-process coach: delivered one env step later
    assert runner.latest is not None and runner.latest.time_s == 0.0
    # a remote/slow coach never gets lockstep, even when asked for
    slow = CoachRunner(SleepyCoach(0.3), fallback=None, min_latency_s=0.05, lockstep_s=0.5)
    assert slow.lockstep_s == 0.0
    slow.maybe_request(0.0, make_input)
    t0 = time.perf_counter()
    slow.poll(0.05)
    assert time.perf_counter() - t0 < 0.05 and slow.latest is None


def test_soft_threshold_follows_a_lower_force_limit():
    """alpha softens from 20 N at the default 30 N limit (bit-identical), from 2/3 of a lower one;
    an explicit threshold at or above the limit is refused with a clear message."""

    assert AdaptorConfig().soft_threshold_n == 20.0
    assert AdaptorConfig(force_limit_n=60.0).soft_threshold_n == 20.0
    assert AdaptorConfig(force_limit_n=15.0).soft_threshold_n == 10.0
    assert AdaptorConfig(force_limit_n=15.0, alpha_soft_threshold_n=5.0).soft_threshold_n == 5.0
    with pytest.raises(ValueError, match="alpha_soft_threshold_n must lie in"):
        AdaptorConfig(force_limit_n=15.0, alpha_soft_threshold_n=20.0)
    with pytest.raises(ValueError, match="force limit must be > 0"):
        AdaptorConfig(force_limit_n=0.0)


def test_our_mujoco_arm_scales_k_to_its_reference_mass_and_not_the_rotation(env):
    """R1/R2 (TaskSpec: 7 kg, rotation "none"): out of contact K_final = K_filt * clip(M_eff / 7 kg,
    1, 5) per axis, the damping critical on M_eff; K_o = 0.15 of the unscaled K (the wrist carries
    no armature: scaled with the translation it saturated the drill's wrist torques)."""
    assert env.task.reference_mass_kg == 7.0 and env.task.rotation_scale == "none"
    env.reset(0)
    s = env.robot_state()
    cfg = AdaptorConfig().for_task(env.task)
    assert cfg.reference_mass_kg == 7.0 and cfg.rotation_scale == "none"
    ad = Adaptor(SleepyCoach(0.0), ImpedanceRange(300, 1500), cfg)
    ad.reset(s, make_input)
    ad.set_action(s, np.zeros(7))
    ad.tick(s)
    m_eff = np.diag(ad.controller.last_lambda)[:3]
    scale = np.clip(m_eff / 7.0, 1.0, 5.0)
    k_filt = ad._k_filter.value
    assert np.allclose(ad.k_final, k_filt * scale * ad.alpha)
    assert np.allclose(ad.gains.damping_ns_per_m, 2 * 0.7 * np.sqrt(ad.k_final * m_eff))
    assert np.allclose(ad.gains.rot_stiffness_nm_per_rad, 0.15 * k_filt * ad.alpha)
    # an explicit mode wins over the task's
    assert AdaptorConfig(rotation_scale="inertia").for_task(env.task).rotation_scale == "inertia"
    with pytest.raises(ValueError, match="rotation_scale"):
        AdaptorConfig(rotation_scale="lambda")


def test_row_feedforward_damps_the_velocity_error_out_of_contact_only(env):
    """``row_feedforward``: out of contact the damper acts on v - row / env step, in contact on v."""
    env.reset(0)
    s = env.robot_state()
    ad = Adaptor(
        SleepyCoach(0.0), ImpedanceRange(300, 1500), AdaptorConfig(row_feedforward=True).for_task(env.task)
    )
    assert not ad.compiled  # the compiled tick does not cover it: the reference tick runs
    seen = []
    compute = ad.controller.compute

    def spy(state, pos, rot, gains, twist=None, extra=None):
        seen.append(None if twist is None else twist.copy())
        return compute(state, pos, rot, gains, twist, extra)

    ad.controller.compute = spy
    ad.reset(s, make_input)
    ad.set_action(s, np.array([0.2, 0.0, -0.1, 0.0, 0.0, 0.0, -1.0]))  # 1 cm, -0.5 cm per 50 ms
    ad.tick(s)
    assert np.allclose(seen[-1], [0.2, 0.0, -0.1, 0.0, 0.0, 0.0])  # m/s
    s.wrench_base_n[:3] = [0.0, 0.0, 40.0]
    for _ in range(30):  # the 20 ms low-passed force passes the contact onset
        ad.tick(s)
    assert ad.in_contact and seen[-1] is None
