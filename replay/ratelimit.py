"""Reverb's samples-per-insert rate limiter, for batches.

With ``samples_per_insert`` (SPI) set, the learner is kept to about SPI sampled transitions per
inserted one: ``diff = inserted * SPI - sampled`` must stay within ``offset ± tolerance``, where
``offset = SPI * min_size_to_sample`` (the samples the first ``min_size_to_sample`` transitions
owe). An insert waits while ``diff`` is above the band (the learner is behind), a sample while it
is below (the actors are behind). A whole batch is admitted when ``diff`` is inside the band before
it, so a band narrower than one batch cannot deadlock: at most one side is ever blocked. Without
SPI only ``min_size_to_sample`` applies. Counts are transitions, not batches.
"""

from __future__ import annotations

import math


class RateLimiter:
    def __init__(self, samples_per_insert: float | None = None, min_size_to_sample: int = 1,
                 tolerance: float | None = None):
        if samples_per_insert is not None and not (math.isfinite(samples_per_insert) and samples_per_insert > 0):
            raise ValueError(f"samples_per_insert must be a positive number, got {samples_per_insert!r}")
        if not isinstance(min_size_to_sample, int) or min_size_to_sample < 1:
            raise ValueError(f"min_size_to_sample must be a positive integer, got {min_size_to_sample!r}")
        spi = samples_per_insert
        if tolerance is None:  # default band: the samples owed by 1000 transitions either way
            tolerance = 1000.0 * (spi or 1.0)
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"rate limiter tolerance must be a number >= 0, got {tolerance!r}")
        self.samples_per_insert, self.min_size_to_sample, self.tolerance = spi, min_size_to_sample, float(tolerance)
        self.inserted = 0  # transitions admitted
        self.sampled = 0  # transitions handed out in minibatches

    def _diff(self) -> float:
        spi = self.samples_per_insert
        return (self.inserted - self.min_size_to_sample) * spi - self.sampled

    def can_insert(self) -> bool:
        return self.samples_per_insert is None or self._diff() <= self.tolerance

    def can_sample(self, size: int) -> bool:
        if size < self.min_size_to_sample:
            return False
        return self.samples_per_insert is None or self._diff() >= -self.tolerance

    def state(self) -> dict[str, int]:
        return {"inserted": self.inserted, "sampled": self.sampled}

    def load(self, state: dict[str, int]) -> None:
        self.inserted, self.sampled = int(state["inserted"]), int(state["sampled"])
