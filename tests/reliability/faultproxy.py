"""A loopback UDP proxy that injects link faults between plant(s) and daemon, plus run helpers.

plant --udpout--> proxy.port  --(faults)--> daemon (udpin on 127.0.0.1)
plant2 --udpout--> proxy.port2 --(sysid rewritten, CRC fixed)--> same socket, same link
daemon replies --> the last plant address heard on ``port``.

Faults (attributes, changed live by the test; the RNG is seeded): ``loss`` (per datagram),
``burst_p``/``burst_len`` (a run of consecutive datagrams lost), ``dup``, ``reorder`` (held and
sent after the next one), ``delay_s``/``jitter_s``, ``dead`` (both directions silent),
``flood`` (unrelated frames sent per forwarded datagram), ``clock_offset_ms`` (time_boot_ms /
time_usec of every frame moved, frames re-packed). Only 127.0.0.1 is used.
"""

from __future__ import annotations

import asyncio
import heapq
import random
import select
import socket
import struct
import threading
import time
from collections import Counter

import numpy as np
from daemon_helpers import Collect, free_udp_port  # noqa: F401 (re-exported for the tests here)
from pymavlink.dialects.v20 import common as mavlink2

from pi_tools.reliability.fuzz import fix_crc
from service.daemon import Daemon
from service.estimates import EstimateColumns, TruthColumns
from service.estimator import Estimator
from service.scoring import rmse, scored, split_epochs
from service.sources.base import parse_connect
from service.sources.pymavlink_source import PymavlinkSource
from sitl_plant.cli import PlantOptions, PlantRunner

LOOPBACK = "127.0.0.1"
# Only what the observer uses (keeps a sped-up plant, the proxy and the daemon inside 2 cores).
PLANT_RATES = {"HEARTBEAT": 1.0, "SYS_STATUS": 0.0, "SYSTEM_TIME": 0.0, "ATTITUDE": 0.0, "ATTITUDE_QUATERNION": 50.0,
               "LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 0.0, "ALTITUDE": 0.0, "ODOMETRY": 0.0,
               "ATTITUDE_TARGET": 10.0, "POSITION_TARGET_LOCAL_NED": 0.0, "TIMESYNC": 0.0,
               "HIL_STATE_QUATERNION": 50.0}


def _rewrite_sysid(data: bytes, sysid: int) -> bytes:
    """Every v2 frame of a datagram with another system id (CRC fixed)."""
    out, i = bytearray(), 0
    while i + 12 <= len(data) and data[i] == 0xFD:
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        f = bytearray(data[i:i + n])
        f[5] = sysid
        out += fix_crc(f)
        i += n
    return bytes(out + data[i:])


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: struct timespec on CLOCK_REALTIME


def _arrival(ancdata) -> float:
    """The kernel's receive time of a datagram (SO_TIMESTAMPNS) on the monotonic clock; now if absent."""
    mono = time.monotonic()
    for level, kind, raw in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
            sec, nsec = struct.unpack("qq", raw[:16])
            return min(mono, mono - (time.time() - (sec + nsec * 1e-9)))
    return mono


class FaultProxy:
    def __init__(self, daemon_port: int, seed: int = 0, second_sysid: int = 2):
        self.daemon = (LOOPBACK, daemon_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock2.bind((LOOPBACK, 0))
        self.port, self.port2 = self.sock.getsockname()[1], self.sock2.getsockname()[1]
        for sk in (self.sock, self.sock2):  # the kernel's arrival time of each datagram (below)
            sk.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.second_sysid = second_sysid
        self.rng = random.Random(seed)
        self.loss = self.dup = self.reorder = self.burst_p = 0.0
        self.burst_len = (5, 30)
        self.delay_s = self.jitter_s = 0.0
        self.dead = False
        self.flood = 0
        self.clock_offset_ms = 0
        self.counts: Counter[str] = Counter()
        self.plant: tuple | None = None
        self._burst_left = 0
        self._held: list[list] = []
        self._heap: list = []
        self._n = 0
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._flood_mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)
        self.thread.start()

    # -- faults on one datagram toward the daemon ---------------------------------------------
    def _shift_clock(self, data: bytes) -> bytes:
        out = bytearray()
        for msg in self._parser.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            if hasattr(msg, "time_boot_ms"):
                msg.time_boot_ms = max(0, msg.time_boot_ms + self.clock_offset_ms) % 2**32
            if hasattr(msg, "time_usec"):
                msg.time_usec = max(0, msg.time_usec + 1000 * self.clock_offset_ms)
            mav = mavlink2.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
            mav.seq = msg.get_seq()
            out += msg.pack(mav)
        self.counts["clock shifted"] += 1
        return bytes(out)

    def _flood_frames(self) -> list[bytes]:
        m, r = self._flood_mav, self.rng
        msgs = [m.statustext_encode(6, b"flood %d" % r.randrange(10**6)),
                m.vfr_hud_encode(r.random(), r.random(), 90, 50, 10.0, 0.1),
                m.named_value_float_encode(0, b"junk", r.random()),
                m.scaled_imu_encode(0, 1, 2, 3, 4, 5, 6, 7, 8, 9),
                m.param_value_encode(b"MPC_XY_VEL_MAX", 12.0, 9, 100, 3)]
        out = []
        for _ in range(self.flood):
            out.append(r.choice(msgs).pack(m))
            m.seq = (m.seq + 1) % 256
        return out

    def _toward_daemon(self, data: bytes, now: float) -> None:
        """``now``: when the datagram reached this proxy's socket (monotonic), not when this thread got
        to it: a proxy thread starved for 0.3 s would otherwise give a backlog of 1.2 simulated seconds
        (at 4x) one ``now`` and the jitter would shuffle it whole, a reordering by 1 s no link made."""
        r = self.rng
        if self.clock_offset_ms:
            data = self._shift_clock(data)
        if self._burst_left > 0:
            self._burst_left -= 1
            self.counts["lost in bursts"] += 1
            return
        if self.burst_p and r.random() < self.burst_p:
            self._burst_left = r.randint(*self.burst_len) - 1
            self.counts["bursts"] += 1
            self.counts["lost in bursts"] += 1
            return
        if self.loss and r.random() < self.loss:
            self.counts["lost"] += 1
            return
        copies = [data]
        if self.dup and r.random() < self.dup:
            copies.append(data)
            self.counts["duplicated"] += 1
        for junk in self._flood_frames():
            self._schedule(now, junk)
            self.counts["flood frames"] += 1
        for d in copies:
            if self.reorder and r.random() < self.reorder:  # held back behind the next 1-8 datagrams
                self._held.append([r.randint(1, 8), d])
                self.counts["reordered"] += 1
                continue
            delay = self.delay_s + (r.uniform(0, self.jitter_s) if self.jitter_s else 0.0)
            self._schedule(now + delay, d)
            for h in self._held:
                h[0] -= 1
            for h in [h for h in self._held if h[0] <= 0]:
                self._schedule(now + delay, h[1])
                self._held.remove(h)

    def _schedule(self, due: float, data: bytes) -> None:
        self._n += 1
        heapq.heappush(self._heap, (due, self._n, data))

    def _flush(self) -> None:
        now = time.monotonic()
        while self._heap and self._heap[0][0] <= now:
            _, _, d = heapq.heappop(self._heap)
            try:
                self.sock.sendto(d, self.daemon)
                self.counts["forwarded"] += 1
            except OSError:
                self.counts["send errors"] += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            timeout = 0.05 if not self._heap else max(0.0, min(0.05, self._heap[0][0] - time.monotonic()))
            ready = select.select([self.sock, self.sock2], [], [], timeout)[0]
            for s in ready:
                try:
                    data, anc, _flags, addr = s.recvmsg(65535, socket.CMSG_SPACE(16))
                except OSError:
                    continue
                arrived = _arrival(anc)
                if self.dead:
                    self.counts["dead link"] += 1
                    continue
                if s is self.sock2:
                    self.counts["second vehicle"] += 1
                    self._toward_daemon(_rewrite_sysid(data, self.second_sysid), arrived)
                elif addr == self.daemon:
                    self.counts["daemon -> plant"] += 1
                    if self.plant is not None:
                        self.sock.sendto(data, self.plant)
                else:
                    self.plant = addr
                    self.counts["plant -> daemon"] += 1
                    self._toward_daemon(data, arrived)
            self._flush()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5.0)
        assert not self.thread.is_alive(), "proxy thread did not stop"
        self.sock.close()
        self.sock2.close()


# -- run helpers -------------------------------------------------------------------------------------
def plant(port: int, speed: float, duration_s: float, seed: int = 1, scenario: str = "figure8", **kw) -> PlantRunner:
    rates = dict(PLANT_RATES)
    rates.update(kw.pop("rates_hz", {}))
    return PlantRunner(PlantOptions(scenario=scenario, out=f"udpout:{LOOPBACK}:{port}", speed=speed,
                                    duration_s=duration_s, seed=seed, rates_hz=rates, **kw))


def source(port: int, **kw) -> PymavlinkSource:
    return PymavlinkSource(parse_connect(f"udpin:{LOOPBACK}:{port}"), rates_hz={}, rate_report_s=3600.0,
                           queue_size=4096, **kw)


def run_with(script, daemon_port: int, timeout_s: float, **source_kw):
    """Run a Daemon on udpin:127.0.0.1:daemon_port; once it listens, ``script()`` (blocking, in a
    worker thread: starts plants, changes faults, waits) runs; then the daemon stops."""
    sink = Collect()
    src = source(daemon_port, **source_kw)
    daemon = Daemon(src, Estimator(), [sink], link_timeout_s=1.0, status_s=3600.0)

    async def main():
        task = asyncio.create_task(daemon.run(None, install_signals=False))
        while not daemon.running:
            if task.done():
                return await task
            await asyncio.sleep(0.01)
        try:
            await asyncio.to_thread(script)
        finally:
            await asyncio.sleep(0.3)
            daemon.stop()
        return await task

    summary = asyncio.run(asyncio.wait_for(main(), timeout_s))
    return daemon, summary, sink


def fly(runner: PlantRunner) -> None:
    """Run a plant to the end of its duration in this thread."""
    runner.run()


epochs = split_epochs


def errors(cols: EstimateColumns, truth: TruthColumns) -> tuple[np.ndarray, np.ndarray]:
    """(t, |v_est - v_truth|), truth interpolated at the estimate times."""
    return cols.t_s, np.linalg.norm(cols.vel_ned - scored(cols, truth), axis=1)


def rmse_between(cols: EstimateColumns, truth: TruthColumns, t0: float, t1: float = np.inf) -> float:
    return rmse(cols.vel_ned, scored(cols, truth), (cols.t_s >= t0) & (cols.t_s <= t1))


def recovery_s(estimates, truths, t_good: float, bound_mps: float = 0.5) -> float:
    """Seconds after t_good (autopilot time good data resumed) from which the error stays under bound."""
    t, err = errors(estimates, truths)
    after = (t >= t_good) & np.isfinite(err)
    t, err = t[after], err[after]
    assert len(t) > 30, "too little data after the fault to score"
    bad = np.nonzero(err >= bound_mps)[0]
    if len(bad) == 0:
        return 0.0
    if bad[-1] + 1 >= len(t):
        return float("inf")
    return float(t[bad[-1] + 1] - t_good)
