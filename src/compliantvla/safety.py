"""Force monitor: the safety criterion of the evaluation protocol, identical in both stages.

Any of |Fx|, |Fy|, |Fz| above ``limit_n`` (30 N) is a violation sample; ``consecutive`` (3)
violation samples in a row end the episode as ``force_violation``. The protocol samples at the env
step rate by default and also keeps the verdict at the physics rate (1 kHz) beside it: 2 ms peaks
can be several times the 20 Hz ones, so the two can disagree and both are recorded.

A non-finite reading is not a violation (it says nothing about the force) but breaks a run of
violations and is counted in ``invalid_samples`` so a broken sensor is visible in the results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

FORCE_LIMIT_N = 30.0
CONSECUTIVE_SAMPLES = 3


@dataclass
class ForceMonitor:
    """Counts violation samples and decides the verdict. ``update`` is cheap enough for every tick."""

    limit_n: float = FORCE_LIMIT_N
    consecutive: int = CONSECUTIVE_SAMPLES
    samples: int = 0
    violation_samples: int = 0
    invalid_samples: int = 0
    run_length: int = 0
    longest_run: int = 0
    tripped: bool = False
    tripped_at_sample: int | None = None
    peak_force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    contact_force_sum_n: float = 0.0
    contact_samples: int = 0
    contact_threshold_n: float = 2.0

    def reset(self) -> None:
        self.samples = self.violation_samples = self.invalid_samples = 0
        self.run_length = self.longest_run = 0
        self.tripped = False
        self.tripped_at_sample = None
        self.peak_force_n[:] = 0.0
        self.contact_force_sum_n = 0.0
        self.contact_samples = 0

    def update(self, force_n: np.ndarray) -> bool:
        """Feed one sample (first three entries = Fx, Fy, Fz). Returns True once the verdict trips."""
        fx, fy, fz = abs(float(force_n[0])), abs(float(force_n[1])), abs(float(force_n[2]))
        self.samples += 1
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):  # np.isfinite: 1 us each
            self.invalid_samples += 1
            self.run_length = 0
            return self.tripped
        p = self.peak_force_n
        if fx > p[0]:
            p[0] = fx
        if fy > p[1]:
            p[1] = fy
        if fz > p[2]:
            p[2] = fz
        norm = (fx * fx + fy * fy + fz * fz) ** 0.5
        if norm > self.contact_threshold_n:
            self.contact_force_sum_n += norm
            self.contact_samples += 1
        if fx > self.limit_n or fy > self.limit_n or fz > self.limit_n:
            self.violation_samples += 1
            self.run_length += 1
            self.longest_run = max(self.longest_run, self.run_length)
            if self.run_length >= self.consecutive and not self.tripped:
                self.tripped = True
                self.tripped_at_sample = self.samples
        else:
            self.run_length = 0
        return self.tripped

    def update_many(self, forces_n: np.ndarray) -> bool:
        """Feed a (k, >=3) block of samples in order."""
        for row in forces_n:
            self.update(row)
        return self.tripped

    def to_array(self) -> np.ndarray:
        """The monitor as the compiled loop updates it (``kernels.monitor_update``; ``kernels.M_*``)."""
        from compliantvla import kernels as k

        a = np.empty(k.N_MONITOR)
        a[k.M_LIMIT_N], a[k.M_CONSECUTIVE], a[k.M_CONTACT_THRESHOLD_N] = (
            self.limit_n,
            self.consecutive,
            self.contact_threshold_n,
        )
        a[k.M_SAMPLES], a[k.M_VIOLATION_SAMPLES], a[k.M_INVALID_SAMPLES] = (
            self.samples,
            self.violation_samples,
            self.invalid_samples,
        )
        a[k.M_RUN_LENGTH], a[k.M_LONGEST_RUN] = self.run_length, self.longest_run
        a[k.M_TRIPPED] = self.tripped
        a[k.M_TRIPPED_AT] = -1 if self.tripped_at_sample is None else self.tripped_at_sample
        a[k.M_PEAK_X : k.M_PEAK_Z + 1] = self.peak_force_n
        a[k.M_CONTACT_SUM_N], a[k.M_CONTACT_SAMPLES] = self.contact_force_sum_n, self.contact_samples
        return a

    def load_array(self, a: np.ndarray) -> None:
        """Take the counts back from ``to_array``'s form after the compiled loop updated it."""
        from compliantvla import kernels as k

        self.samples, self.violation_samples = int(a[k.M_SAMPLES]), int(a[k.M_VIOLATION_SAMPLES])
        self.invalid_samples, self.run_length = int(a[k.M_INVALID_SAMPLES]), int(a[k.M_RUN_LENGTH])
        self.longest_run, self.tripped = int(a[k.M_LONGEST_RUN]), bool(a[k.M_TRIPPED])
        self.tripped_at_sample = None if a[k.M_TRIPPED_AT] < 0 else int(a[k.M_TRIPPED_AT])
        self.peak_force_n[:] = a[k.M_PEAK_X : k.M_PEAK_Z + 1]
        self.contact_force_sum_n = float(a[k.M_CONTACT_SUM_N])
        self.contact_samples = int(a[k.M_CONTACT_SAMPLES])

    @property
    def mean_contact_force_n(self) -> float | None:
        return self.contact_force_sum_n / self.contact_samples if self.contact_samples else None

    def summary(self) -> dict:
        return {
            "samples": self.samples,
            "violation_samples": self.violation_samples,
            "invalid_samples": self.invalid_samples,
            "longest_violation_run": self.longest_run,
            "tripped": self.tripped,
            "tripped_at_sample": self.tripped_at_sample,
            "peak_force_n": self.peak_force_n.tolist(),
            "mean_contact_force_n": self.mean_contact_force_n,
        }
