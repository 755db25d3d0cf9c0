"""A capture of the link: every MAVLink frame a source received, as a standard ``.tlog``.

Each record is the receiver's wall clock at the frame's arrival (8 bytes, big-endian µs) and the
frame's bytes exactly as received (pymavlink's ``get_msgbuf()``), so ``pi-observer replay`` of
the capture gives the live run's samples, and QGroundControl, MAVProxy and pymavlink read it.
The event loop only appends to a buffer; a writer thread writes, flushes and syncs it to disk
every ``flush_s`` (a power loss loses at most that much), so a slow disk never holds the loop.
A buffer past ``max_buffer`` bytes (the disk has stalled) drops frames, counted; a write error
is logged once and counted; either makes the capture a failed output (``pi-observer run`` exits 1).
"""

from __future__ import annotations

import logging
import os
import struct
import threading
from collections import Counter
from pathlib import Path

log = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q")


class TlogCapture:
    """Append (wall-clock µs, frame) records to ``path`` (opened, truncated, at construction: a bad
    path raises OSError there); ``close`` writes the rest and joins the writer thread."""

    def __init__(self, path: str | Path, flush_s: float = 0.5, max_buffer: int = 64 << 20, fsync: bool = True):
        self.path = Path(path)
        self.flush_s, self.max_buffer, self.fsync = flush_s, max_buffer, fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")  # noqa: SIM115 - held open for the run, closed by close()
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = False
        self.frames = 0  # recorded (handed to the writer)
        self.dropped = 0  # not recorded: the buffer was full
        self.written_bytes = 0
        self.errors: Counter[str] = Counter()
        self._thread = threading.Thread(target=self._run, name="tlog-capture", daemon=True)
        self._thread.start()

    def write(self, stamp_us: int, frame: bytes | bytearray) -> None:
        """One record; never blocks on the disk."""
        with self._lock:
            if len(self._buf) + len(frame) + 8 > self.max_buffer:
                self.dropped += 1
                return
            self._buf += _STAMP.pack(stamp_us & 0xFFFF_FFFF_FFFF_FFFF)
            self._buf += frame
            self.frames += 1

    @property
    def failed(self) -> bool:
        """Frames were lost (dropped, or a write failed)."""
        return bool(self.dropped or self.errors)

    def describe_failure(self) -> str:
        parts = [f"{self.dropped} frames dropped (disk too slow)"] if self.dropped else []
        parts += [f"{k} x{v}" for k, v in self.errors.items()]
        return f"tlog capture {self.path}: " + ", ".join(parts)

    def _run(self) -> None:
        while True:
            self._wake.wait(self.flush_s)
            self._wake.clear()
            closing = self._closing
            self._write_out()
            if closing:
                return

    def _write_out(self) -> None:
        with self._lock:
            chunk, self._buf = self._buf, bytearray()
        if not chunk or self._f.closed:
            return
        try:
            self._f.write(chunk)
            self._f.flush()
            if self.fsync:
                os.fsync(self._f.fileno())
            self.written_bytes += len(chunk)
        except OSError as exc:
            key = f"write: {type(exc).__name__}"
            if not self.errors:
                log.error("tlog capture %s: %s (frames are lost; counted)", self.path, exc)
            self.errors[key] += 1

    def close(self) -> None:
        """Write what is buffered, sync, close; safe to call twice."""
        if self._closing:
            return
        self._closing = True
        self._wake.set()
        self._thread.join(timeout=30.0)
        if self._thread.is_alive():  # pragma: no cover - a disk that hangs for 30 s
            self.errors["close: writer thread did not finish"] += 1
            return
        try:
            self._f.close()
        except OSError as exc:
            self.errors[f"close: {type(exc).__name__}"] += 1
