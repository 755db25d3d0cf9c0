"""Estimates published back over MAVLink 2, so a GCS or MAVProxy can plot them beside the vehicle's.

Sent from ``source_system`` (default 1, the vehicle's, so a GCS groups it with the vehicle) and
component 191, MAV_COMP_ID_ONBOARD_COMPUTER (a companion computer), at most ``rate_hz`` per second
(default 10, on the caller's wall clock; of a write of several rows, the last is the one sent):

- DEBUG_VECT "PIOBS_V": x, y, z = vn, ve, vd (m/s), time_usec = the estimate's autopilot time;
- NAMED_VALUE_FLOAT "PIOBS_WN" = ||W|| and "PIOBS_GAIN" = the thrust gain (time_boot_ms = autopilot
  time); with ``weights=True`` also "PIOBS_DN", "PIOBS_DE", "PIOBS_DD" (drag), "PIOBS_BN", "PIOBS_BE";
- HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID) so the component is listed;
- STATUSTEXT (severity WARNING) for an airframe change ("pi-observer: airframe changed: ...", in
  50-character chunks sharing one id), so a ground station shows it;
- ODOMETRY only with ``odometry=True``: the model position and estimated velocity in LOCAL_NED,
  attitude and covariances unknown (NaN), estimator_type MAV_ESTIMATOR_TYPE_NAIVE ("no real
  covariance feedback"): an external estimate, not a sensor. Do not send it to an autopilot that
  fuses external vision (PX4 EKF2_EV_CTRL): PX4 routes every non-MOCAP ODOMETRY into its vision input.

Out over UDP (``udpout:HOST:PORT``, default 127.0.0.1:14551), non-blocking; socket errors
(ECONNREFUSED when nobody listens, EAGAIN) are counted in ``errors`` and ignored.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink2

from pi_common.endpoints import EndpointError, parse_endpoint

from ..estimates import EstimateColumns
from .base import SinkBase, count_failure

log = logging.getLogger(__name__)

DEFAULT_URL = "udpout:127.0.0.1:14551"
SOURCE_COMPONENT = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
VECT_NAME = b"PIOBS_V"
WEIGHT_VALUE_NAMES = (b"PIOBS_GAIN", b"PIOBS_DN", b"PIOBS_DE", b"PIOBS_DD", b"PIOBS_BN", b"PIOBS_BE")
STATUSTEXT_PREFIXES = ("airframe changed",)  # the events a ground station is told of (STATUSTEXT)


def parse_udpout(url: str) -> tuple[str, int]:
    """'udpout:127.0.0.1:14551' -> ('127.0.0.1', 14551); ValueError otherwise (pi_common.endpoints' grammar)."""
    try:
        ep = parse_endpoint(url, ("udpout",))
    except EndpointError as exc:
        raise ValueError(f"mavlink out: expected udpout:HOST:PORT: {exc}") from None
    return ep.host, ep.port


class _Writer:
    """The file pymavlink writes packed frames to: one datagram each, errors counted."""

    def __init__(self, sock: socket.socket, errors: Counter):
        self.sock, self.errors, self.sent = sock, errors, 0

    def write(self, buf: bytes) -> None:
        try:
            self.sock.send(buf)
            self.sent += 1
        except OSError as exc:  # ECONNREFUSED (nobody listens), EAGAIN: counted, the next one is tried
            count_failure(self.errors, f"send: {exc.strerror or type(exc).__name__}", exc, "mavlink out", log)


class MavlinkOutSink(SinkBase):
    """Publishes each estimate (rate-limited) as DEBUG_VECT + NAMED_VALUE_FLOAT (+ ODOMETRY)."""

    def __init__(self, url: str = DEFAULT_URL, source_system: int = 1, source_component: int = SOURCE_COMPONENT,
                 rate_hz: float = 10.0, weights: bool = False, odometry: bool = False, heartbeat: bool = True):
        super().__init__()
        self.url = url
        self.addr = parse_udpout(url)
        self.min_dt = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.weights, self.odometry, self.heartbeat = weights, odometry, heartbeat
        self.published = 0
        self.skipped = 0
        self.texts_sent = 0  # STATUSTEXT messages (events) sent
        self._text_id = 0
        self._next = -math.inf  # wall time the next send is due
        self._last_hb = -math.inf
        sock = socket.socket(socket.AF_INET6 if ":" in self.addr[0] else socket.AF_INET, socket.SOCK_DGRAM)
        self._sock: socket.socket | None = sock
        sock.setblocking(False)
        sock.connect(self.addr)  # connected: a refused port is reported (and counted)
        self._writer = _Writer(sock, self.errors)
        self.mav = mavlink2.MAVLink(self._writer, srcSystem=source_system, srcComponent=source_component)

    @property
    def frames_sent(self) -> int:
        """Datagrams the OS accepted."""
        return self._writer.sent

    def write(self, cols: EstimateColumns, wall_s: float | None = None) -> None:
        """Send the last row if one is due (every 1/rate_hz of wall clock), else count it skipped."""
        if self._sock is None or len(cols) == 0:
            return
        wall_s = time.time() if wall_s is None else wall_s
        if self.heartbeat and wall_s - self._last_hb >= 1.0:
            self._last_hb = wall_s
            self._send(lambda: self.mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                       mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                       mavlink2.MAV_STATE_ACTIVE))
        if wall_s < self._next - 1e-6:
            self.skipped += len(cols)
            return
        self.skipped += len(cols) - 1
        # A schedule, not "min_dt since the last": jittery input still averages rate_hz.
        self._next = self._next + self.min_dt if wall_s - self._next < self.min_dt else wall_s + self.min_dt
        t = float(cols.t_s[-1])
        t_us, t_ms = max(0, int(round(t * 1e6))), max(0, int(round(t * 1e3))) & 0xFFFFFFFF
        v = [float(x) for x in cols.vel_ned[-1]]
        self._send(lambda: self.mav.debug_vect_send(VECT_NAME, t_us, *v))
        self._send(lambda: self.mav.named_value_float_send(t_ms, b"PIOBS_WN", float(cols.w_norm[-1])))
        names = WEIGHT_VALUE_NAMES if self.weights else WEIGHT_VALUE_NAMES[:1]
        for name, w in zip(names, cols.weights[-1]):
            self._send(lambda name=name, w=w: self.mav.named_value_float_send(t_ms, name, float(w)))
        if self.odometry:
            p = [float(x) for x in cols.pos_ned[-1]]
            nan = math.nan
            self._send(lambda: self.mav.odometry_send(
                t_us, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_NED, *p, [nan, 0, 0, 0], *v,
                nan, nan, nan, [nan] + [0.0] * 20, [nan] + [0.0] * 20,
                estimator_type=mavlink2.MAV_ESTIMATOR_TYPE_NAIVE))
        self.published += 1

    def event(self, text: str, level: str = "info", t_s: float | None = None) -> None:
        """An airframe change goes out as STATUSTEXT (severity WARNING), in chunks of 50 characters
        sharing one id (MAVLink 2's long-text form), so a ground station shows it."""
        if self._sock is None or not text.startswith(STATUSTEXT_PREFIXES):
            return
        raw = f"pi-observer: {text}".encode("ascii", "replace")
        self._text_id = self._text_id % 65535 + 1
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)] or [b""]
        for seq, chunk in enumerate(chunks):
            self._send(lambda c=chunk, q=seq: self.mav.statustext_send(mavlink2.MAV_SEVERITY_WARNING, c,
                                                                        id=self._text_id, chunk_seq=q))
        self.texts_sent += 1

    def _send(self, fn) -> None:
        """Pack and send one message; a packing error is counted, never raised."""
        try:
            fn()
        except Exception as exc:
            count_failure(self.errors, f"pack: {type(exc).__name__}", exc, "mavlink out", log)

    def close(self) -> None:
        """Close the socket; safe twice."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
