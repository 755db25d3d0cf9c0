"""Fast tlog frame scanning and decoding of the hot messages, in bulk.

The hot messages (HEARTBEAT, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ATTITUDE_TARGET,
HIL_STATE_QUATERNION) are CRC-checked and decoded many frames at a time: a numba kernel checks
the X.25 (CRC-16/MCRF4XX) checksum exactly as pymavlink does (over the frame after the magic up
to the end of the payload, then the message's crc_extra) and copies each payload zero-extended
to its full length (MAVLink 2 truncates trailing zeros); numpy then reads the fields through a
structured dtype built from pymavlink's own generated classes (wire order, largest type first).
Every other message keeps going through pymavlink's ``decode``.

``FastMessage`` quacks like a pymavlink message for ``service.decode.MavlinkDecoder``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import ardupilotmega as mavlink

HOT_IDS = (0, 30, 31, 32, 83, 115)
MAX_PAYLOAD = 255
_STRUCT_TO_NUMPY = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2", "B": "u1", "b": "i1",
                    "f": "<f4", "d": "<f8"}

# scan_run stop reasons
SCAN_END, SCAN_NO_MAGIC, SCAN_TRUNCATED = 0, 1, 2


@dataclass(frozen=True)
class Spec:
    """One hot message, as pymavlink's generated class describes it."""

    msgid: int
    name: str
    crc_extra: int
    size: int  # full payload length (bytes)
    dtype: np.dtype  # structured, wire order (pymavlink's ordered_fieldnames)
    wire_names: tuple[str, ...]
    array_names: frozenset[str]


def _spec(msgid: int) -> Spec:
    cls = mavlink.mavlink_map[msgid]
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    assert fmt[0] == "<", fmt
    # '<Q4ffffiii...': a count prefixes an array field
    codes: list[tuple[int, str]] = []
    count = ""
    for ch in fmt[1:]:
        if ch.isdigit():
            count += ch
            continue
        codes.append((int(count) if count else 1, ch))
        count = ""
    names = tuple(cls.ordered_fieldnames)
    assert len(codes) == len(names), (cls.msgname, fmt, names)
    fields, arrays = [], set()
    for name, (n, ch) in zip(names, codes):
        if ch not in _STRUCT_TO_NUMPY:
            raise ValueError(f"{cls.msgname}: field type {ch!r} not supported by the fast decoder")
        if n > 1:
            fields.append((name, _STRUCT_TO_NUMPY[ch], (n,)))
            arrays.add(name)
        else:
            fields.append((name, _STRUCT_TO_NUMPY[ch]))
    dtype = np.dtype(fields)
    assert dtype.itemsize == cls.unpacker.size, (cls.msgname, dtype.itemsize, cls.unpacker.size)
    return Spec(msgid, cls.msgname, cls.crc_extra, cls.unpacker.size, dtype, names, frozenset(arrays))


SPECS: dict[int, Spec] = {i: _spec(i) for i in HOT_IDS}
_SLOT = np.full(256, -1, dtype=np.int64)  # msgid -> index in HOT_IDS (all hot ids are < 256)
for _k, _i in enumerate(HOT_IDS):
    _SLOT[_i] = _k
_CRC_EXTRA = np.array([SPECS[i].crc_extra for i in HOT_IDS], dtype=np.int64)
_SIZE = np.array([SPECS[i].size for i in HOT_IDS], dtype=np.int64)
_PAY_W = int(_SIZE.max())


class FastMessage:
    """A decoded frame with pymavlink's message interface (what MavlinkDecoder reads)."""

    def __init__(self, name: str, msgid: int, src_system: int, src_component: int, fields: dict):
        self._type, self._id, self._src, self._comp = name, msgid, src_system, src_component
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._id

    def get_srcSystem(self) -> int:
        return self._src

    def get_srcComponent(self) -> int:
        return self._comp

    def to_dict(self) -> dict:
        return {"mavpackettype": self._type} | {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def __repr__(self) -> str:
        return f"FastMessage({self.to_dict()})"


def message_from_record(spec: Spec, rec, src_system: int, src_component: int) -> FastMessage:
    """A FastMessage from one structured record (Python ints/floats, arrays as lists)."""
    vals = rec.tolist()
    fields = {}
    for name, v in zip(spec.wire_names, vals):
        fields[name] = v.tolist() if name in spec.array_names else v
    return FastMessage(spec.name, spec.msgid, src_system, src_component, fields)


# --- kernels -------------------------------------------------------------------------------------
@njit(cache=True)
def scan_run(data, i, starts, ends, ids, sysids):
    """Walk tlog records from byte ``i`` (8-byte stamp, then a frame) while they are whole frames.

    Returns (frames recorded, i at the stop, reason): SCAN_END when fewer than 9 bytes remain,
    SCAN_NO_MAGIC when no magic follows the stamp, SCAN_TRUNCATED when the frame (or its header)
    does not fit; the caller handles the damage at ``i`` as the plain scanner does."""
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
def _x25(data, a, b, extra):
    crc = 0xFFFF
    for p in range(a, b):
        tmp = (data[p] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    tmp = (extra ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def check_and_copy(data, starts, ends, slots, crc_extra, sizes, payload, ok):
    """For each frame (slot: index of its hot id): ok[j] = its CRC matches; payload[j] = its
    payload zero-extended (or cut) to the message's full length."""
    for j in range(starts.shape[0]):
        k = starts[j]
        end = ends[j]
        s = slots[j]
        plen = np.int64(data[k + 1])
        if data[k] == 0xFD:
            hdr = 10
            sig = 13 if (data[k + 2] & 1) else 0
        else:
            hdr = 6
            sig = 0
        crc_end = end - 2 - sig
        stored = np.int64(data[crc_end]) | (np.int64(data[crc_end + 1]) << 8)
        ok[j] = _x25(data, k + 1, crc_end, np.int64(crc_extra[s])) == stored
        size = sizes[s]
        m = plen if plen < size else size
        base = k + hdr
        for p in range(m):
            payload[j, p] = data[base + p]
        for p in range(m, size):
            payload[j, p] = 0


def scan_buffers(nbytes: int):
    """Output arrays for scan_run on a file of ``nbytes`` (a record is at least 16 bytes)."""
    cap = nbytes // 16 + 2
    return (np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64))


@dataclass
class HotBatch:
    """The hot frames of one run of frames: CRC verdicts and decoded records by message id."""

    ok: np.ndarray  # (M,) bool, per hot frame
    row: np.ndarray  # (M,) int64: the frame's index in records[msgid]
    records: dict[int, np.ndarray]  # msgid -> structured array (wire order)


def decode_hot(data: np.ndarray, starts: np.ndarray, ends: np.ndarray, ids: np.ndarray) -> HotBatch:
    """CRC-check and decode hot frames (every id in HOT_IDS)."""
    M = len(starts)
    slots = _SLOT[ids]
    payload = np.empty((M, _PAY_W), np.uint8)
    ok = np.empty(M, np.bool_)
    if M:
        check_and_copy(data, starts, ends, slots, _CRC_EXTRA, _SIZE, payload, ok)
    row = np.zeros(M, np.int64)
    records = {}
    for s, msgid in enumerate(HOT_IDS):
        sel = np.flatnonzero(slots == s)
        if len(sel) == 0:
            continue
        spec = SPECS[msgid]
        records[msgid] = np.ascontiguousarray(payload[sel, :spec.size]).view(spec.dtype).reshape(len(sel))
        row[sel] = np.arange(len(sel))
    return HotBatch(ok, row, records)


def crc_ok(frame: bytes) -> bool:
    """One frame's CRC, checked as MAVLink does (for tests and single frames)."""
    from pymavlink.generator.mavcrc import x25crc

    sig = 13 if frame[0] == 0xFD and frame[2] & 1 else 0
    hdr_crc_end = len(frame) - 2 - sig
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == 0xFD else frame[5]
    extra = mavlink.mavlink_map[msgid].crc_extra
    crc = x25crc(bytes(frame[1:hdr_crc_end]) + bytes([extra])).crc
    return crc == (frame[hdr_crc_end] | frame[hdr_crc_end + 1] << 8)
