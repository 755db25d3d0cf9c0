"""Fast tlog reading: scan frames by their headers, decode (CRC-checked) only the messages used.

A tlog record is an 8-byte big-endian recorder stamp (µs) then one MAVLink 1 (0xFE) or 2 (0xFD)
frame. The recorder stamp is never used for timing: samples carry the autopilot's own clock.
Damage (a byte run that is no frame, a truncated tail, a CRC error) is counted, described once,
and skipped; reading goes on at the next plausible record.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..decode import POSITION_PRIORITY, USED_MESSAGE_IDS, MavlinkDecoder
from ..samples import GroundTruth, Sample, geodetic_to_ned
from . import LogError, ReadStats

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
IFLAG_SIGNED = 0x01
SIMSTATE_ID = 164  # ArduPilot's simulator state (ardupilotmega dialect): truth lat/lng, no time
WANTED_IDS = frozenset(USED_MESSAGE_IDS.values()) | {SIMSTATE_ID}
_ID_NAMES = {v: k for k, v in USED_MESSAGE_IDS.items()} | {SIMSTATE_ID: "SIMSTATE"}
# Position messages made redundant once the best position source is locked (never decoded then).
_BEST = POSITION_PRIORITY[0]
_LOWER_POSITION_IDS = {USED_MESSAGE_IDS[n]: n for n in POSITION_PRIORITY[1:]}


def frame_len(data: bytes, k: int) -> int:
    """Length of the frame whose magic is at ``k`` (0 if no magic, or the header is cut off)."""
    m = data[k]
    if m == MAGIC_V2:
        if k + 3 > len(data):
            return 0
        return 12 + data[k + 1] + (13 if data[k + 2] & IFLAG_SIGNED else 0)
    if m == MAGIC_V1:
        return 8 + data[k + 1] if k + 2 <= len(data) else 0
    return 0


def resync(data: bytes, k: int) -> int | None:
    """Start of the next plausible record whose frame magic is at or after ``k``: the frame fits
    and the record after it also starts with a magic (or the file ends there)."""
    n = len(data)
    while True:
        a, b = data.find(b"\xfd", k), data.find(b"\xfe", k)
        if a < 0 and b < 0:
            return None
        k = b if a < 0 else a if b < 0 else min(a, b)
        flen = frame_len(data, k)
        end = k + flen
        if flen and end <= n and (end == n or (end + 8 < n and data[end + 8] in (MAGIC_V1, MAGIC_V2))):
            return k - 8
        k += 1


def scan_frames(data: bytes, wanted: frozenset[int], stats: ReadStats) -> Iterator[tuple[int, int, int, int]]:
    """Yield (start, end, msgid, sysid) of the frames whose id is in ``wanted``; count the rest by
    id in ``stats.not_decoded`` and damage in ``stats``. Reads headers only."""
    n = len(data)
    i = 0
    not_decoded = stats.not_decoded
    frames = 0
    while i + 8 < n:
        k = i + 8
        m = data[k]
        if m == MAGIC_V2 and k + 10 <= n:
            end = k + 12 + data[k + 1] + (13 if data[k + 2] & IFLAG_SIGNED else 0)
            msgid = data[k + 7] | (data[k + 8] << 8) | (data[k + 9] << 16)
            sysid = data[k + 5]
        elif m == MAGIC_V1 and k + 6 <= n:
            end = k + 8 + data[k + 1]
            msgid, sysid = data[k + 5], data[k + 3]
        elif m in (MAGIC_V1, MAGIC_V2):
            end = n + 1  # header cut off: truncated
            msgid = sysid = -1
        else:
            j = resync(data, k + 1)
            stats.damaged("damage: bytes that are no MAVLink frame",
                          f"no MAVLink frame at byte {k}" + (f" (resynchronised at byte {j + 8})" if j is not None else
                                                            " (nothing readable after it)"))
            if j is None:
                break
            i = j
            continue
        if end > n:
            stats.damaged("damage: truncated frame", f"truncated frame at byte {k}: needs {end - k} bytes, "
                                                      f"{n - k} left")
            break
        frames += 1
        if msgid in wanted:
            yield k, end, msgid, sysid
        else:
            not_decoded[msgid] = not_decoded.get(msgid, 0) + 1
        i = end
    if 0 < n - i <= 8 and frames:
        stats.damaged("damage: truncated frame", f"truncated record at byte {i}: {n - i} bytes, no frame")
    stats.frames += frames


class SimstateTruth:
    """ArduPilot SIMSTATE (lat/lng degE7, no time, no altitude, no velocity) -> truth positions,
    stamped with the vehicle's latest timed message; velocity by central differences later."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.ne: list[tuple[float, float]] = []

    def add(self, msg, t_s: float | None, origin: tuple[float, float, float] | None, stats: ReadStats) -> None:
        """One SIMSTATE message (skipped, counted, without a time or a position origin)."""
        if t_s is None or origin is None:
            stats.skipped["SIMSTATE: before the first timed message / position origin"] += 1
            return
        p = geodetic_to_ned(msg.lat * 1e-7, msg.lng * 1e-7, origin[2], origin)
        self.t.append(t_s)
        self.ne.append((float(p[0]), float(p[1])))

    def arrays(self, reboot_back_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), vel_ned (K, 3)) with vd NaN; differences never span a backwards time step."""
        t = np.asarray(self.t, dtype=float)
        ne = np.asarray(self.ne, dtype=float).reshape(len(t), 2)
        vel = np.full((len(t), 3), np.nan)
        if len(t) < 3:
            return t, vel
        seg = np.concatenate([[0], np.cumsum(np.diff(t) <= 0)])  # split at repeats and back steps
        for s in np.unique(seg):
            idx = np.nonzero(seg == s)[0]
            if len(idx) >= 3:
                vel[idx, :2] = np.gradient(ne[idx], t[idx], axis=0)
        ok = np.isfinite(vel[:, 0])
        return t[ok], vel[ok]


class TlogSource:
    """Samples of one vehicle from a tlog, in file order, through the live MavlinkDecoder."""

    def __init__(self, path: str | Path, target_system: int | None = None):
        self.path = Path(path)
        self.decoder = MavlinkDecoder(target_system=target_system)
        self.stats = ReadStats()
        self.simstate = SimstateTruth()
        self.fraction = 0.0  # of the file read (progress)

    def _truth_arrays(self):
        """SIMSTATE truth as (t, vel) arrays, or None when the log has none."""
        if not self.simstate.t:
            return None
        self.stats.truth_source = "SIMSTATE (velocity from differenced lat/lng; no vertical)"
        return self.simstate.arrays()

    def __iter__(self) -> Iterator[Sample]:
        data = self.path.read_bytes()
        if not data:
            raise LogError("empty file (0 bytes)")
        return self._samples(data)

    def _samples(self, data: bytes) -> Iterator[Sample]:
        parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        dec, stats = self.decoder, self.stats
        last_time: float | None = None
        size = len(data)
        for start, end, msgid, sysid in scan_frames(data, WANTED_IDS, stats):
            self.fraction = end / size
            target = dec.target_system
            if target is not None:
                if sysid != target:  # as the decoder would: counted, never decoded
                    dec.other_systems[sysid] += 1
                    dec.ignored["other system"] += 1
                    continue
                if dec.position_source == _BEST and msgid in _LOWER_POSITION_IDS:
                    dec.ignored[f"{_LOWER_POSITION_IDS[msgid]} (position taken from {_BEST})"] += 1
                    continue
            try:
                msg = parser.decode(bytearray(data[start:end]))
            except mavlink.MAVError as exc:
                kind = "CRC error" if "CRC" in str(exc) else "undecodable frame"
                stats.damaged(f"damage: {kind}", f"{kind} at byte {start} ({_ID_NAMES.get(msgid, msgid)}): {exc}")
                continue
            if msgid == SIMSTATE_ID:
                if dec.target_system is not None and sysid == dec.target_system:
                    self.simstate.add(msg, last_time, dec.origin, stats)
                continue
            sample = dec.decode(msg)
            if sample is not None:
                if not isinstance(sample, GroundTruth):
                    last_time = sample.t_s
                yield sample
            elif msgid != 0 and sysid == dec.target_system:
                t = getattr(msg, "time_boot_ms", None)
                if t is not None and math.isfinite(t):
                    last_time = t * 1e-3

    def finish(self) -> dict:
        """After iteration: the decoder's counts merged into the stats, and SIMSTATE truth."""
        self.stats.skipped.update(self.decoder.ignored)
        return {"truth": self._truth_arrays(), "target_system": self.decoder.target_system}
