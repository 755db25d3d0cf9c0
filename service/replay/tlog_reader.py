"""tlog reading: scan records by their headers, decode only the messages used, through the live
decoder's rules.

A tlog record is an 8-byte big-endian recorder stamp (µs) then one MAVLink 1 (0xFE) or 2 (0xFD)
frame. Samples carry the autopilot's own clock; the recorder stamp is each frame's arrival time,
used only to time the truth that has no time of its own (SIM_STATE, SIMSTATE, a PX4
HIL_STATE_QUATERNION with time_usec 0), by the decoder's rule: the same as live.
Damage (a byte run that is no frame, a truncated tail, a CRC error) is counted, described once,
and skipped; reading goes on at the next plausible record.

The fast path (default) CRC-checks and decodes the used frames in bulk (service/wire.py) and
hands them to ``MavlinkDecoder.decode_frames`` a chunk at a time: ``batches()`` gives the samples
as columns (the replay's path), iterating gives them one by one. The plain path (``fast=False``,
the reference) decodes every used frame with pymavlink and the decoder one message at a time, as
the live link does; both give the same samples and counts (tests/replay/test_fast_decode.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .. import wire
from ..decode import FrameBatch, MavlinkDecoder
from ..epochs import DUPLICATE, classify
from ..sample_columns import SampleColumns
from ..samples import Sample
from . import LogError, ReadStats

CHUNK_FRAMES = 32768  # used frames per batch (bounds memory; the estimator steps a chunk at a time)
_WANTED = np.array(sorted(wire.ID_NAMES), dtype=np.int64)
_STAMP_BYTES = np.arange(wire.TLOG_STAMP_LEN, dtype=np.int64)


def stamps_s(arr: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The recorder stamps (s) of the records whose frames start at ``starts``: the 8 bytes
    before each frame, big-endian µs."""
    raw = arr[starts[:, None] - wire.TLOG_STAMP_LEN + _STAMP_BYTES]
    return np.ascontiguousarray(raw).view(">u8").reshape(len(starts)).astype(np.float64) * 1e-6


class SimstateTruth:
    """ArduPilot SIMSTATE truth positions (north, east; the decoder times them by their arrival
    on the vehicle's clock) -> velocity by central differences within a clock epoch. Used only
    where the log has no SIM_STATE (whose velocity is the simulator's own)."""

    def __init__(self) -> None:
        self.t: list[np.ndarray] = []
        self.ne: list[np.ndarray] = []

    def add(self, cols: SampleColumns) -> None:
        if len(cols.sim_t):
            self.t.append(cols.sim_t)
            self.ne.append(cols.sim_ne)

    def __len__(self) -> int:
        return sum(len(t) for t in self.t)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), vel_ned (K, 3)) with vd NaN: differences never span a step back of the clock
        (service.epochs with back_s = 0), and a repeated time is dropped."""
        t = np.concatenate(self.t) if self.t else np.zeros(0)
        ne = np.concatenate(self.ne) if self.ne else np.zeros((0, 2))
        verdict, ep = classify(t, back_s=0.0, confirm=1)
        keep = verdict != DUPLICATE
        t, ne, ep = t[keep], ne[keep], ep[keep]
        vel = np.full((len(t), 3), np.nan)
        for e in np.unique(ep):
            idx = np.flatnonzero(ep == e)
            if len(idx) >= 3:
                vel[idx, :2] = np.gradient(ne[idx], t[idx], axis=0)
        ok = np.isfinite(vel[:, 0])
        return t[ok], vel[ok]


class TlogSource:
    """Samples of one vehicle from a tlog, in file order, through the live MavlinkDecoder."""

    def __init__(self, path: str | Path, target_system: int | None = None, fast: bool = True):
        self.path = Path(path)
        self.fast = fast  # False: every used frame through pymavlink's decode (the reference path)
        self.decoder = MavlinkDecoder(target_system=target_system)
        self.stats = ReadStats()
        self.simstate = SimstateTruth()
        self.fraction = 0.0  # of the file read (progress)

    def __iter__(self) -> Iterator[Sample]:
        for cols in self.batches():
            yield from cols.to_samples()

    def batches(self) -> Iterator[SampleColumns]:
        """The samples as columns, a chunk of the file at a time (plain path: one message each)."""
        data = self.path.read_bytes()
        if not data:
            raise LogError("empty file (0 bytes)")
        arr = np.frombuffer(data, dtype=np.uint8)
        parser = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
        for starts, ends, ids, sysids in self._chunks(data, arr):
            if self.fast:
                cols = self.decoder.decode_frames(self._frames(parser, data, arr, starts, ends, ids, sysids,
                                                               stamps_s(arr, starts)))
                self.simstate.add(cols)
                self.fraction = int(ends[-1]) / len(data)
                yield cols
            else:
                yield from self._plain(parser, data, starts, ends, ids)

    def _plain(self, parser, data: bytes, starts, ends, ids) -> Iterator[SampleColumns]:
        for start, end, msgid in zip(starts.tolist(), ends.tolist(), ids.tolist()):
            msg = self._decode_frame(parser, data, start, end, msgid)
            if msg is None:
                continue
            cols = self.decoder.decode_message(msg, int.from_bytes(data[start - 8:start], "big") * 1e-6)
            self.simstate.add(cols)
            self.fraction = end / len(data)
            if len(cols):
                yield cols

    def _frames(self, parser, data: bytes, arr: np.ndarray, starts, ends, ids, sysids, arrival) -> FrameBatch:
        """The frames of a chunk decoded in bulk; a CRC failure is counted in pymavlink's words
        and left out (were pymavlink to accept the frame, its message is used)."""
        recs = wire.decode_records(arr, starts, ends, ids)
        keep = recs.ok.copy()
        row, records = recs.row, recs.records
        for j in np.flatnonzero(~recs.ok).tolist():
            msg = self._decode_frame(parser, data, int(starts[j]), int(ends[j]), int(ids[j]))
            rec = None if msg is None else wire.record_from_message(msg)
            if rec is not None:
                m = int(ids[j])
                row[j] = len(records.get(m, ()))
                records[m] = np.concatenate([records[m], rec]) if m in records else rec
                keep[j] = True
        return FrameBatch(ids[keep], sysids[keep], row[keep], records, arrival_s=arrival[keep])

    def _decode_frame(self, parser, data: bytes, start: int, end: int, msgid: int):
        """pymavlink's decode of one frame; None (counted as damage) when it is corrupt."""
        try:
            return parser.decode(bytearray(data[start:end]))
        except mavlink.MAVError as exc:
            kind = "CRC error" if "CRC" in str(exc) else "undecodable frame"
            self.stats.damaged(f"damage: {kind}", f"{kind} at byte {start} ({wire.ID_NAMES.get(msgid, msgid)}): {exc}")
            return None

    def _chunks(self, data: bytes, arr: np.ndarray) -> Iterator[tuple[np.ndarray, ...]]:
        """The used frames (starts, ends, msgids, sysids), at most CHUNK_FRAMES at a time; the
        others are counted by id in ``stats.not_decoded``."""
        not_decoded = self.stats.not_decoded
        for starts, ends, ids, sysids in self._runs(data, arr):
            wanted = np.isin(ids, _WANTED)
            unw = ids[~wanted]
            if len(unw):
                u, first, cnt = np.unique(unw, return_index=True, return_counts=True)
                for x in np.argsort(first, kind="stable"):
                    not_decoded[int(u[x])] += int(cnt[x])
            w = np.flatnonzero(wanted)
            for a in range(0, len(w), CHUNK_FRAMES):
                sel = w[a:a + CHUNK_FRAMES]
                yield starts[sel], ends[sel], ids[sel], sysids[sel]

    def _runs(self, data: bytes, arr: np.ndarray) -> Iterator[tuple[np.ndarray, ...]]:
        """Runs of whole frames (starts, ends, msgids, sysids: every frame), in file order, with
        the damage between them counted."""
        stats = self.stats
        n = len(data)
        bufs = wire.scan_buffers(n)
        i = frames = 0
        while True:
            c, i, reason = wire.scan_run(arr, i, *bufs)
            frames += c
            if c:
                yield tuple(b[:c].copy() for b in bufs)
            if reason == wire.SCAN_END:
                break
            k = i + wire.TLOG_STAMP_LEN
            if reason == wire.SCAN_NO_MAGIC:
                j = wire.resync(data, k + 1)
                stats.damaged("damage: bytes that are no MAVLink frame",
                              f"no MAVLink frame at byte {k}" + (f" (resynchronised at byte {j + 8})" if j is not None
                                                                else " (nothing readable after it)"))
                if j is None:
                    break
                i = j
                continue
            m = data[k]
            whole_header = (m == wire.MAGIC_V2 and k + 10 <= n) or (m == wire.MAGIC_V1 and k + 6 <= n)
            need = wire.frame_len(data, k) if whole_header else n + 1 - k
            stats.damaged("damage: truncated frame", f"truncated frame at byte {k}: needs {need} bytes, {n - k} left")
            break
        if 0 < n - i <= 8 and frames:
            stats.damaged("damage: truncated frame", f"truncated record at byte {i}: {n - i} bytes, no frame")
        stats.frames += frames

    def finish(self) -> dict:
        """After iteration: the decoder's counts merged into the stats; the truth's source, and
        SIMSTATE truth where the log has no truth samples (SIM_STATE is preferred)."""
        self.stats.skipped.update(self.decoder.ignored)
        truth = None
        if self.decoder.truth_source is not None:
            self.stats.truth_source = self.decoder.truth_source
        elif len(self.simstate):
            self.stats.truth_source = "SIMSTATE (velocity from differenced lat/lng; no vertical)"
            truth = self.simstate.arrays()
        return {"truth": truth, "target_system": self.decoder.target_system}

