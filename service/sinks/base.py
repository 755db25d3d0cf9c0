"""The one interface every sink implements. A sink never stops estimation: an I/O failure is
logged (once per kind) and counted, and the sink keeps accepting calls."""

from __future__ import annotations

import logging
from collections import Counter
from typing import Protocol

from ..estimator import Estimate, EstimateColumns
from ..samples import GroundTruth


class Sink(Protocol):
    """Receives the estimation loop's output."""

    def estimate(self, est: Estimate, wall_s: float) -> None:
        """One live estimate (``wall_s``: the receiver's wall clock, time.time())."""

    def truth(self, gt: GroundTruth) -> None:
        """A simulator-truth sample, when the source has one."""

    def event(self, text: str, level: str = "info", t_s: float | None = None) -> None:
        """Something that happened (link lost, reboot, reset...), for the user's event log."""

    def close(self) -> None:
        """Flush and release; safe to call twice."""


class BatchSink(Protocol):
    """A sink that can also take a whole run at once (replay's fast path)."""

    def columns(self, cols: EstimateColumns, truth_t, truth_vel) -> None:
        """All estimates of a run as columns, with the truth stream (arrays, may be empty)."""


def count_failure(errors: Counter, kind: str, what: str, path, exc: BaseException, log: logging.Logger) -> None:
    """The sinks' failure policy: count every ``kind`` of I/O failure, log the first of each."""
    errors[kind] += 1
    if errors[kind] == 1:
        log.warning("%s %s to %s failed (logged once, counted): %s", what, kind, path, exc)
