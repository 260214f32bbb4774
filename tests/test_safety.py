import numpy as np

from compliantvla.safety import ForceMonitor


def feed(mon, values):
    return [mon.update(np.array([v, 0.0, 0.0])) for v in values]


def test_exactly_three_consecutive_samples_trip():
    mon = ForceMonitor(limit_n=30, consecutive=3)
    assert feed(mon, [31, 31, 10, 31, 31]) == [False] * 5
    assert not mon.tripped and mon.violation_samples == 4 and mon.longest_run == 2
    assert feed(mon, [31]) == [True]
    assert mon.tripped_at_sample == 6


def test_limit_is_strict_and_any_axis_counts():
    mon = ForceMonitor()
    for _ in range(5):
        mon.update(np.array([30.0, -30.0, 30.0]))
    assert mon.violation_samples == 0 and not mon.tripped
    for f in ([0, -31, 0], [0, 0, 31], [31, 0, 0]):
        mon.update(np.array(f, dtype=float))
    assert mon.tripped
    assert np.allclose(mon.peak_force_n, [31, 31, 31])


def test_nan_sample_breaks_a_run_and_is_counted():
    mon = ForceMonitor()
    mon.update(np.array([40.0, 0, 0]))
    mon.update(np.array([40.0, 0, 0]))
    mon.update(np.array([np.nan, 0, 0]))
    mon.update(np.array([40.0, 0, 0]))
    assert not mon.tripped and mon.invalid_samples == 1
    mon.update_many(np.array([[40.0, 0, 0], [40.0, 0, 0]]))
    assert mon.tripped


def test_reset_and_mean_contact_force():
    mon = ForceMonitor(contact_threshold_n=2.0)
    feed(mon, [1.0, 4.0, 6.0])
    assert mon.mean_contact_force_n == 5.0
    mon.reset()
    assert mon.samples == 0 and mon.mean_contact_force_n is None and not mon.peak_force_n.any()
