"""MAVLink on the wire, in one place: frame layout, scanning, the X.25 checksum, the message-id
table of the messages the service reads, and their payloads as numpy records.

MAVLink 2 frame: magic 0xFD, payload length, incompat flags, compat flags, seq, sysid, compid,
msgid (3 bytes, little-endian), payload, CRC (2), signature (13, when incompat bit 0 is set).
MAVLink 1: magic 0xFE, length, seq, sysid, compid, msgid (1 byte), payload, CRC. The CRC is
X.25 (CRC-16/MCRF4XX) over the frame after the magic up to the end of the payload, then the
message's ``crc_extra``, exactly as pymavlink computes it. MAVLink 2 truncates trailing zero
bytes of a payload; a record is the payload zero-extended to its full length (as pymavlink does).

The tlog record (an 8-byte big-endian recorder stamp, then one frame) is scanned here too, by a
compiled kernel: the replay's only frame scanner. The service reads a frame's fields through a
structured dtype built from pymavlink's own generated class (wire order, largest type first),
so a record from the bulk path and one built from a pymavlink message are the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import ardupilotmega as _dialect

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
TLOG_STAMP_LEN = 8
MAX_PAYLOAD = 255

# The message ids the service reads (the decoder's table; the replay decodes only these).
USED_MESSAGE_IDS = {
    "HEARTBEAT": 0, "ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "LOCAL_POSITION_NED": 32,
    "GLOBAL_POSITION_INT": 33, "ATTITUDE_TARGET": 83, "SIM_STATE": 108, "HIL_STATE_QUATERNION": 115,
    "SIMSTATE": 164,  # ArduPilot's simulator state (ardupilotmega dialect): truth lat/lng, no time
    "HOME_POSITION": 242, "EXTENDED_SYS_STATE": 245, "ODOMETRY": 331,
}
ID_NAMES = {v: k for k, v in USED_MESSAGE_IDS.items()}

# scan_run stop reasons
SCAN_END, SCAN_NO_MAGIC, SCAN_TRUNCATED = 0, 1, 2

_STRUCT_TO_NUMPY = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2", "B": "u1", "b": "i1",
                    "f": "<f4", "d": "<f8"}


# --- frame headers (Python, one frame) ---------------------------------------------------------
def frame_len(buf, k: int = 0) -> int:
    """Length of the frame whose magic is at ``k`` (0 if no magic there, or the header is cut off)."""
    n = len(buf)
    if k >= n:
        return 0
    m = buf[k]
    if m == MAGIC_V2:
        return 12 + buf[k + 1] + (SIGNATURE_LEN if buf[k + 2] & IFLAG_SIGNED else 0) if k + 3 <= n else 0
    if m == MAGIC_V1:
        return 8 + buf[k + 1] if k + 2 <= n else 0
    return 0


def frame_msgid(f) -> int | None:
    """The message id of a frame (None when the header is incomplete or there is no magic)."""
    if len(f) >= 10 and f[0] == MAGIC_V2:
        return f[7] | f[8] << 8 | f[9] << 16
    if len(f) >= 6 and f[0] == MAGIC_V1:
        return f[5]
    return None


def _crc_span(f) -> tuple[int, int]:
    """(first byte, end) of the bytes the CRC covers, without crc_extra."""
    sig = SIGNATURE_LEN if f[0] == MAGIC_V2 and f[2] & IFLAG_SIGNED else 0
    return 1, len(f) - 2 - sig


def crc_extra(msgid: int | None) -> int | None:
    """The message's crc_extra (None for no id, or one pymavlink does not know)."""
    cls = _dialect.mavlink_map.get(msgid)
    return None if cls is None else cls.crc_extra


def frame_crc(f, extra: int) -> int:
    """The X.25 checksum a frame should carry."""
    a, b = _crc_span(f)
    return int(x25(np.frombuffer(bytes(f), dtype=np.uint8), a, b, extra))


def crc_ok(frame) -> bool:
    """Whether one frame's CRC is right (its message id must be known)."""
    extra = crc_extra(frame_msgid(frame))
    _, end = _crc_span(frame)
    return extra is not None and frame_crc(frame, extra) == (frame[end] | frame[end + 1] << 8)


def fix_crc(f: bytearray) -> bytearray:
    """Write the CRC a (possibly mutated) frame of a known message id should carry, in place,
    where its header's payload length puts it; other frames are left as they are."""
    if len(f) >= 12 and f[0] == MAGIC_V2:
        hl = 10
    elif len(f) >= 8 and f[0] == MAGIC_V1:
        hl = 6
    else:
        return f
    extra = crc_extra(frame_msgid(f))
    end = hl + f[1]
    if extra is None or len(f) < end + 2:
        return f
    crc = int(x25(np.frombuffer(bytes(f), dtype=np.uint8), 1, end, extra))
    f[end:end + 2] = bytes((crc & 0xFF, crc >> 8))
    return f


def resync(data: bytes, k: int) -> int | None:
    """Start of the next plausible tlog record whose frame magic is at or after ``k``: the frame
    fits and the record after it also starts with a magic (or the file ends there)."""
    n = len(data)
    while True:
        a, b = data.find(b"\xfd", k), data.find(b"\xfe", k)
        if a < 0 and b < 0:
            return None
        k = b if a < 0 else a if b < 0 else min(a, b)
        flen = frame_len(data, k)
        end = k + flen
        if flen and end <= n and (end == n or (end + TLOG_STAMP_LEN < n and
                                                data[end + TLOG_STAMP_LEN] in (MAGIC_V1, MAGIC_V2))):
            return k - TLOG_STAMP_LEN
        k += 1


# --- kernels ---------------------------------------------------------------------------------------
def _x25_tables() -> np.ndarray:
    """X.25 as tables (4, 256) for four bytes a step. One byte is crc' = (crc >> 8) ^ T0[(crc ^ b) &
    0xFF] (pymavlink's ``x25crc.accumulate``: tmp = b ^ (crc & 0xFF); tmp ^= tmp << 4; crc = crc >> 8
    ^ tmp << 8 ^ tmp << 3 ^ tmp >> 4, which depends on the low byte only through tmp). The step is
    linear over XOR, so with x = crc ^ (b0 | b1 << 8), four bytes are crc' = T3[x & 0xFF] ^
    T2[x >> 8] ^ T1[b2] ^ T0[b3], Tk[i] being byte i then k zero bytes from 0: independent look-ups
    instead of a chain."""
    x = np.arange(256, dtype=np.int64)
    tmp = (x ^ (x << 4)) & 0xFF
    t = [((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF]
    for _ in range(3):
        t.append((t[-1] >> 8) ^ t[0][t[-1] & 0xFF])
    return np.stack(t)


_X25 = _x25_tables()


@njit(cache=True)
def x25(data, a, b, extra):
    """X.25 checksum of data[a:b] then the byte ``extra`` (pymavlink's x25crc)."""
    crc = 0xFFFF
    p = a
    while p + 3 < b:
        x = crc ^ (np.int64(data[p]) | (np.int64(data[p + 1]) << 8))
        crc = _X25[3, x & 0xFF] ^ _X25[2, x >> 8] ^ _X25[1, data[p + 2]] ^ _X25[0, data[p + 3]]
        p += 4
    while p < b:
        crc = (crc >> 8) ^ _X25[0, (crc ^ data[p]) & 0xFF]
        p += 1
    return (crc >> 8) ^ _X25[0, (crc ^ extra) & 0xFF]


@njit(cache=True)
def scan_run(data, i, starts, ends, ids, sysids):
    """Walk tlog records from byte ``i`` (8-byte stamp, then a frame) while they are whole frames.

    Returns (frames recorded, i at the stop, reason): SCAN_END when fewer than 9 bytes remain,
    SCAN_NO_MAGIC when no magic follows the stamp, SCAN_TRUNCATED when the frame (or its header)
    does not fit; the caller handles the damage at ``i``."""
    n = data.shape[0]
    c = 0
    while i + 8 < n:
        k = i + 8
        m = data[k]
        if m == 0xFD and k + 10 <= n:
            end = k + 12 + np.int64(data[k + 1]) + (13 if (data[k + 2] & 1) else 0)
            msgid = np.int64(data[k + 7]) | (np.int64(data[k + 8]) << 8) | (np.int64(data[k + 9]) << 16)
            sysid = np.int64(data[k + 5])
        elif m == 0xFE and k + 6 <= n:
            end = k + 8 + np.int64(data[k + 1])
            msgid = np.int64(data[k + 5])
            sysid = np.int64(data[k + 3])
        elif m == 0xFD or m == 0xFE:
            return c, i, 2
        else:
            return c, i, 1
        if end > n:
            return c, i, 2
        starts[c] = k
        ends[c] = end
        ids[c] = msgid
        sysids[c] = sysid
        c += 1
        i = end
    return c, i, 0


@njit(cache=True)
def _check_and_copy(data, starts, ends, slots, extras, sizes, payload, ok):
    """For each frame (slot: index of its id in the spec table): ok[j] = its CRC matches;
    payload[j] = its payload zero-extended (or cut) to the message's full length."""
    for j in range(starts.shape[0]):
        k = starts[j]
        s = slots[j]
        plen = np.int64(data[k + 1])
        if data[k] == 0xFD:
            hdr = 10
            sig = 13 if (data[k + 2] & 1) else 0
        else:
            hdr = 6
            sig = 0
        crc_end = ends[j] - 2 - sig
        stored = np.int64(data[crc_end]) | (np.int64(data[crc_end + 1]) << 8)
        ok[j] = x25(data, k + 1, crc_end, np.int64(extras[s])) == stored
        size = sizes[s]
        m = plen if plen < size else size
        base = k + hdr
        for p in range(m):
            payload[j, p] = data[base + p]
        for p in range(m, size):
            payload[j, p] = 0


def scan_buffers(nbytes: int):
    """Output arrays for scan_run on ``nbytes`` of tlog (a record is at least 16 bytes)."""
    cap = nbytes // 16 + 2
    return (np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64))


# --- payloads as records ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Spec:
    """One message, as pymavlink's generated class describes it."""

    msgid: int
    name: str
    crc_extra: int
    size: int  # full payload length (bytes)
    dtype: np.dtype  # structured, wire order (pymavlink's ordered_fieldnames)
    wire_names: tuple[str, ...]


def _spec(msgid: int) -> Spec:
    cls = _dialect.mavlink_map[msgid]
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    assert fmt[0] == "<", fmt
    codes: list[tuple[int, str]] = []  # '<Q4ffffiii...': a count prefixes an array field
    count = ""
    for ch in fmt[1:]:
        if ch.isdigit():
            count += ch
            continue
        codes.append((int(count) if count else 1, ch))
        count = ""
    names = tuple(cls.ordered_fieldnames)
    assert len(codes) == len(names), (cls.msgname, fmt, names)
    fields = []
    for name, (n, ch) in zip(names, codes):
        if ch not in _STRUCT_TO_NUMPY:
            raise ValueError(f"{cls.msgname}: field type {ch!r} not supported")
        fields.append((name, _STRUCT_TO_NUMPY[ch], (n,)) if n > 1 else (name, _STRUCT_TO_NUMPY[ch]))
    dtype = np.dtype(fields)
    assert dtype.itemsize == cls.unpacker.size, (cls.msgname, dtype.itemsize, cls.unpacker.size)
    return Spec(msgid, cls.msgname, cls.crc_extra, cls.unpacker.size, dtype, names)


SPECS: dict[int, Spec] = {i: _spec(i) for i in sorted(ID_NAMES)}
_IDS = tuple(SPECS)
_SLOT = {i: s for s, i in enumerate(_IDS)}
_EXTRA = np.array([SPECS[i].crc_extra for i in _IDS], dtype=np.int64)
_SIZE = np.array([SPECS[i].size for i in _IDS], dtype=np.int64)
_PAY_W = int(_SIZE.max())
_SLOT_OF = np.full(max(_IDS) + 1, -1, dtype=np.int64)
for _s, _i in enumerate(_IDS):
    _SLOT_OF[_i] = _s


@dataclass
class Records:
    """Frames of used ids checked and decoded in bulk: CRC verdicts and records by message id."""

    ok: np.ndarray  # (M,) bool, per frame
    row: np.ndarray  # (M,) int64: the frame's index in records[msgid]
    records: dict[int, np.ndarray]  # msgid -> structured array (wire order)


def decode_records(data: np.ndarray, starts: np.ndarray, ends: np.ndarray, ids: np.ndarray) -> Records:
    """CRC-check and decode frames (every id in USED_MESSAGE_IDS) of ``data`` (uint8)."""
    M = len(starts)
    slots = _SLOT_OF[ids]
    payload = np.empty((M, _PAY_W), np.uint8)
    ok = np.empty(M, np.bool_)
    if M:
        _check_and_copy(data, starts, ends, slots, _EXTRA, _SIZE, payload, ok)
    row = np.zeros(M, np.int64)
    records = {}
    for s, msgid in enumerate(_IDS):
        sel = np.flatnonzero(slots == s)
        if len(sel) == 0:
            continue
        spec = SPECS[msgid]
        records[msgid] = np.ascontiguousarray(payload[sel, :spec.size]).view(spec.dtype).reshape(len(sel))
        row[sel] = np.arange(len(sel))
    return Records(ok, row, records)


def record_from_message(msg) -> np.ndarray | None:
    """A pymavlink message of a used id as a (1,) record: its frame's payload zero-extended (the
    bytes the bulk path reads), or its field values for a message built rather than received;
    None for another id."""
    spec = SPECS.get(msg.get_msgId())
    if spec is None or spec.name != msg.get_type():
        return None
    buf = getattr(msg, "_msgbuf", None)
    if buf and buf[0] in (MAGIC_V1, MAGIC_V2):
        hl = 10 if buf[0] == MAGIC_V2 else 6
        payload = bytes(buf[hl:hl + buf[1]])[:spec.size].ljust(spec.size, b"\0")
        return np.frombuffer(payload, dtype=spec.dtype).copy()
    return np.array([tuple(getattr(msg, n) for n in spec.wire_names)], dtype=spec.dtype)
