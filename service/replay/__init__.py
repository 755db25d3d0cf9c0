"""Replay of flight logs (tlog, ULog, the plant's tlog + truth) through the live daemon's Estimator."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field


class LogError(ValueError):
    """A log that cannot be replayed at all (empty, not a log, no position); one-line message."""


@dataclass
class ReadStats:
    """What a reader met: skipped messages by reason, undecoded frames by id, damage found."""

    skipped: Counter[str] = field(default_factory=Counter)
    noted: Counter[str] = field(default_factory=Counter)  # damage seen in data that was still used
    not_decoded: Counter[int] = field(default_factory=Counter)  # fast path: frames skipped by message id
    frames: int = 0  # frames (tlog) or topic rows (ULog) read
    damage: list[str] = field(default_factory=list)  # one line per kind of damage, first occurrence
    truth_source: str | None = None

    def damaged(self, kind: str, line: str, skipped: bool = True) -> None:
        """Count one piece of damage of ``kind`` (as skipped data, or noted where the data was still
        used); keep the first line describing it."""
        counter = self.skipped if skipped else self.noted
        if counter[kind] == 0:
            self.damage.append(line)
        counter[kind] += 1
