"""Sources: connection URLs, MAVLink 1 and 2 over UDP, udpout's fixed port and rate requests, serial."""

from __future__ import annotations

import asyncio
import os
import socket
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import free_udp_port
from pymavlink.dialects.v20 import common as mavlink2

from service.samples import AttitudeSample, PositionSample
from service.sources.base import EndpointError, LinkEvent, parse_connect
from service.sources.mavsdk_source import ClockMap, mavsdk_url
from service.sources.pymavlink_source import PymavlinkSource


@pytest.mark.parametrize("text, kind, host, port", [
    ("udpin:127.0.0.1:14540", "udpin", "127.0.0.1", 14540),
    ("udpin://:14540", "udpin", "127.0.0.1", 14540),  # listening binds loopback unless told otherwise
    ("udp://0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
    ("udpout://10.0.0.2:14580", "udpout", "10.0.0.2", 14580),
    ("tcp:127.0.0.1:5760", "tcpout", "127.0.0.1", 5760),
    ("tcpout://[::1]:5760", "tcpout", "::1", 5760),
])
def test_parse_connect_network_forms(text, kind, host, port):
    ep = parse_connect(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)


def test_parse_connect_serial_forms_and_errors():
    assert parse_connect("serial:///dev/ttyACM0:921600").device == "/dev/ttyACM0"
    assert parse_connect("/dev/ttyS1,57600").baud == 57600
    assert parse_connect("serial:/dev/ttyUSB0").baud == 57600
    for bad in ("", "carrier:1:2", "udpout://:14540", "udpin:host:notaport", "udpin:h:70000", "serial://"):
        with pytest.raises(EndpointError):
            parse_connect(bad)
    assert mavsdk_url(parse_connect("udpin:127.0.0.1:14540")) == "udpin://127.0.0.1:14540"
    assert mavsdk_url(parse_connect("/dev/ttyS1,115200")) == "serial:///dev/ttyS1:115200"


def test_clock_map_takes_the_least_delayed_pair():
    cm = ClockMap()
    assert cm.to_autopilot(5.0) is None
    for recv, auto in [(10.003, 1.0), (10.0105, 1.01), (10.0201, 1.02)]:  # delays 3, 0.5, 0.1 ms
        cm.add(recv, auto)
    assert cm.to_autopilot(10.0301) == pytest.approx(1.03, abs=1e-9)


class Vehicle:
    """A scripted autopilot on a loopback UDP socket (pymavlink encoder, MAVLink 1 and 2 frames)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True

    def frame(self, msg, v1: bool = False) -> bytes:
        buf = msg.pack(self.mav, force_mavlink1=v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    async def recv(self, timeout: float = 3.0):
        data, addr = await asyncio.wait_for(asyncio.get_running_loop().sock_recvfrom(self.sock, 65535), timeout)
        return self.rx.parse_buffer(data) or [], addr


async def _items(src, n: int, timeout: float = 3.0) -> list:
    out = []
    while len(out) < n:
        out.append((await asyncio.wait_for(src.__anext__(), timeout)).item)
    return out


@pytest.mark.network
def test_udpout_fixed_local_port_rate_requests_and_both_mavlink_versions():
    local = free_udp_port()

    async def go():
        veh = Vehicle()
        src = PymavlinkSource(parse_connect(f"udpout://127.0.0.1:{veh.port}"), local_port=local,
                              rates_hz={"LOCAL_POSITION_NED": 30.0}, rate_report_s=0.5)
        await src.open()
        try:
            msgs, addr = await veh.recv()  # PX4 must hear us first; from the fixed port
            assert addr == ("127.0.0.1", local) and msgs[0].get_type() == "HEARTBEAT"
            assert msgs[0].get_srcComponent() == 191
            loop = asyncio.get_running_loop()
            send = lambda m, v1=False: loop.sock_sendto(veh.sock, veh.frame(m, v1), ("127.0.0.1", local))
            await send(veh.mav.heartbeat_encode(2, 12, 0, 0, 4), v1=True)  # MAVLink 1 heartbeat
            while True:  # the rate request
                msgs, _ = await veh.recv()
                cmds = [m for m in msgs if m.get_type() == "COMMAND_LONG"]
                if cmds:
                    break
            cmd = cmds[0]
            assert cmd.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL and cmd.param1 == 32
            assert cmd.param2 == pytest.approx(1e6 / 30.0) and cmd.target_system == 1
            await send(veh.mav.command_ack_encode(cmd.command, 0, 0, 0, 255, 191))
            await send(veh.mav.attitude_encode(1500, 0.1, -0.2, 0.3, 0, 0, 0), v1=True)  # MAVLink 1
            await send(veh.mav.local_position_ned_encode(1520, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0))  # MAVLink 2
            stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            stranger.sendto(veh.frame(veh.mav.local_position_ned_encode(1530, 9, 9, 9, 0, 0, 0)), ("127.0.0.1", local))
            stranger.close()
            items = await _items(src, 4)
            await asyncio.sleep(0.7)
            while not src.queue.empty():
                items.append(src.queue.get_nowait().item)
        finally:
            await src.close()
        return src, items

    src, items = asyncio.run(go())
    samples = [i for i in items if not isinstance(i, LinkEvent)]
    events = " | ".join(f"{i.kind}: {i.text}" for i in items if isinstance(i, LinkEvent))
    att = next(s for s in samples if isinstance(s, AttitudeSample))
    pos = next(s for s in samples if isinstance(s, PositionSample))
    assert att.t_s == pytest.approx(1.5) and abs(np.linalg.norm(att.quat_wxyz) - 1) < 1e-9
    assert pos.t_s == pytest.approx(1.52) and pos.pos_ned.tolist() == [1.0, 2.0, -3.0]
    assert len([s for s in samples if isinstance(s, PositionSample)]) == 1  # the stranger's was dropped
    assert src.counts["datagrams from an unexpected address"] == 1
    assert "connected" in events and "LOCAL_POSITION_NED 30 Hz accepted" in events and "rates measured" in events


def test_a_stalled_loop_loses_no_datagram_the_kernel_buffer_holds():
    """The UDP source asks for a 4 MiB kernel buffer (as granted: net.core.rmem_max caps it), so
    telemetry that comes while the process is stalled waits there: a burst sized to the granted
    buffer, sent while the loop is blocked, is read in full (the default buffer held about 200)."""
    from service.sources.pymavlink_source import RECEIVE_BUFFER_BYTES

    port = free_udp_port()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    knob = Path("/proc/sys/net/core/rmem_max")
    rmem_max = int(knob.read_text()) if knob.exists() else RECEIVE_BUFFER_BYTES

    async def go():
        src = PymavlinkSource(parse_connect(f"udpin://127.0.0.1:{port}"))
        await src.open()
        try:
            assert src.receive_buffer is not None and src.receive_buffer >= min(RECEIVE_BUFFER_BYTES, rmem_max)
            n = src.receive_buffer // 4096  # a 60-byte datagram costs the buffer well under 4 KiB
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                for i in range(n):  # sent while the loop is blocked: nothing reads them yet
                    tx.sendto(mav.attitude_encode(i, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav), ("127.0.0.1", port))
            for _ in range(200):
                await asyncio.sleep(0.01)
                if src.counts["datagrams"] >= n:
                    break
        finally:
            await src.close()
        return n, src.counts["datagrams"]

    n, got = asyncio.run(go())
    if rmem_max >= RECEIVE_BUFFER_BYTES:
        assert n >= 1000, n  # a real burst: five times what the default buffer held
    assert got == n, (got, n)


@pytest.mark.slow
def test_serial_link_on_a_pty():
    master, slave = os.openpty()
    path = os.ttyname(slave)

    async def go():
        veh = Vehicle()
        src = PymavlinkSource(parse_connect(f"serial://{path}:115200"), rates_hz={})
        await src.open()
        try:
            burst = b"".join([veh.frame(veh.mav.heartbeat_encode(2, 12, 0, 0, 4)),
                              b"\x00line noise\x01",  # (noise holding a magic byte may take the next frame with it)
                              veh.frame(veh.mav.attitude_encode(100, 0, 0, 0, 0, 0, 0), v1=True),
                              veh.frame(veh.mav.local_position_ned_encode(120, 1, 2, 3, 0, 0, 0))])
            for i in range(0, len(burst), 7):  # a serial link cuts frames anywhere
                os.write(master, burst[i:i + 7])
                await asyncio.sleep(0.001)
            items = []
            while not {"AttitudeSample", "PositionSample"} <= {type(i).__name__ for i in items}:
                items += await _items(src, 1)
            await asyncio.sleep(1.1)  # a heartbeat goes out on the same line
            out = os.read(master, 4096)
        finally:
            await src.close()
        return items, out, veh

    try:
        items, out, veh = asyncio.run(go())
    finally:
        os.close(master)
        os.close(slave)
    assert any(isinstance(i, LinkEvent) and i.kind == "bad data" for i in items)
    assert any(m.get_type() == "HEARTBEAT" for m in veh.rx.parse_buffer(out) or [])


def test_reboot_and_other_systems_follow_the_decoder_and_the_shared_clock_rule():
    """The source's reboot event is service.epochs' rule (3 samples far back, the first ones stale);
    which frames are the vehicle's is the decoder's verdict, not a second filter."""
    from service.epochs import REBOOT_CONFIRM

    async def go():
        src = PymavlinkSource(parse_connect("udpin:127.0.0.1:0"), rates_hz={}, rate_report_s=3600.0,
                              landed_state_hz=0.0, own_system_id=200)
        veh, other = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1), mavlink2.MAVLink(None, srcSystem=7)
        items = []

        def send(msg, link=veh):
            src._on_datagram(msg.pack(link), ("127.0.0.1", 14555), 0)
            link.seq = (link.seq + 1) % 256
            while not src.queue.empty():
                items.append(src.queue.get_nowait().item)

        try:
            send(mavlink2.MAVLink_local_position_ned_message(5, 0, 0, 0, 0, 0, 0))  # before any heartbeat
            send(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
            for ms in range(10_000, 12_000, 100):
                send(mavlink2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0, 0, 0))
            reboots = []
            for k in range(REBOOT_CONFIRM):
                send(mavlink2.MAVLink_attitude_message(100 + 100 * k, 0.0, 0.0, 0.0, 0, 0, 0))
                reboots.append(sum(isinstance(i, LinkEvent) and i.kind == "reboot" for i in items))
            for _ in range(3):
                send(mavlink2.MAVLink_local_position_ned_message(500, 9, 9, 9, 0, 0, 0), other)
        finally:
            if src._rate_task is not None:
                src._rate_task.cancel()
        return src, items, reboots

    src, items, reboots = asyncio.run(go())
    assert reboots == [0] * (REBOOT_CONFIRM - 1) + [1]
    text = next(i.text for i in items if isinstance(i, LinkEvent) and i.kind == "reboot")
    assert "11.90 -> 0.30 s" in text
    others = [i for i in items if isinstance(i, LinkEvent) and i.kind == "other system"]
    assert len(others) == 1 and "system 7" in others[0].text
    assert src.ignored()["system 7 (not the target)"] == 3 and src.ignored()["other system"] == 3
    assert src.ignored()["before the first autopilot heartbeat"] == 1
    assert not any(isinstance(i, PositionSample) for i in items)


def test_a_tcp_burst_is_parsed_in_slices_in_order_and_the_loop_keeps_its_turns():
    from service.sources.pymavlink_source import STREAM_SLICE, _Tcp

    class FakeTransport(asyncio.Transport):
        def __init__(self):
            super().__init__()
            self.reading, self.pauses = True, 0

        def pause_reading(self):
            self.reading, self.pauses = False, self.pauses + 1

        def resume_reading(self):
            self.reading = True

        def is_reading(self):
            return self.reading

        def is_closing(self):
            return False

    async def go():
        veh = Vehicle()
        veh.sock.close()
        src = PymavlinkSource(parse_connect("tcpout://127.0.0.1:5760"), queue_size=100_000)
        positions = (veh.mav.local_position_ned_encode(1000 + k, float(k), 0.0, -1.0, 0, 0, 0) for k in range(400))
        burst = veh.frame(veh.mav.heartbeat_encode(2, 12, 0, 0, 4)) + b"".join(map(veh.frame, positions))  # ~16 KiB
        proto = _Tcp(src)
        tr = FakeTransport()
        proto.connection_made(tr)
        turns = 0

        async def other_task():  # what the estimation loop is: it must run between the slices
            nonlocal turns
            while proto.parsing or turns == 0:
                turns += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(other_task())
        proto.data_received(burst)
        assert proto.parsing and not tr.reading  # one slice parsed; reading paused until the rest is
        await task
        assert not proto.parsing and tr.reading  # all parsed: reading again
        half = len(burst) // 2
        proto.data_received(burst[:half])  # the same again, and the peer closes right after it
        proto.connection_lost(None)
        assert not proto.lost.done()  # reported after the bytes before it
        proto.data_received(burst[half:])  # (asyncio delivers nothing after connection_lost; order kept anyway)
        await asyncio.wait_for(proto.lost, 5.0)
        items = []
        while not src.queue.empty():
            items.append(src.queue.get_nowait().item)
        return burst, items, turns, tr

    burst, items, turns, tr = asyncio.run(go())
    xs = [s.pos_ned[0] for s in items if isinstance(s, PositionSample)]
    assert xs == [float(k) for k in range(400)] * 2  # every frame, in order, none lost at a slice boundary
    assert turns >= len(burst) // STREAM_SLICE  # the other task ran between the slices
    assert tr.pauses >= 1


@pytest.mark.network
def test_minus_one_stops_a_stream_and_the_rates_are_measured_again_once_positions_flow():
    local = free_udp_port()

    async def go():
        veh = Vehicle()
        src = PymavlinkSource(parse_connect(f"udpout://127.0.0.1:{veh.port}"), local_port=local,
                              rates_hz={"ATTITUDE": -1.0, "LOCAL_POSITION_NED": 30.0}, rate_report_s=0.3,
                              landed_state_hz=0.0)
        await src.open()
        loop = asyncio.get_running_loop()
        send = lambda m: loop.sock_sendto(veh.sock, veh.frame(m), ("127.0.0.1", local))
        intervals = {}
        try:
            await veh.recv()
            await send(veh.mav.heartbeat_encode(2, 12, 0, 0, 4))
            while len(intervals) < 2:  # both requests, each acked
                for m in (await veh.recv())[0]:
                    if m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                        intervals[int(m.param1)] = m.param2
                        await send(veh.mav.command_ack_encode(m.command, 0, 0, 0, 255, 191))
            for k in range(8):  # the first window: attitude only (the estimator has no position yet)
                await send(veh.mav.attitude_encode(1000 + 50 * k, 0.0, 0.0, 0.0, 0, 0, 0))
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            for k in range(8):
                await send(veh.mav.local_position_ned_encode(2000 + 50 * k, 1.0, 2.0, -3.0, 0, 0, 0))
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)
        finally:
            await src.close()
        items = []
        while not src.queue.empty():
            items.append(src.queue.get_nowait().item)
        return intervals, [i.text for i in items if isinstance(i, LinkEvent) and i.kind == "rates measured"], [
            i.text for i in items if isinstance(i, LinkEvent) and i.kind == "rates requested"]

    intervals, measured, requested = asyncio.run(go())
    assert intervals == {30: -1.0, 32: pytest.approx(1e6 / 30.0)}
    assert "ATTITUDE stopped accepted" in requested[0] and "LOCAL_POSITION_NED 30 Hz accepted" in requested[0]
    assert len(measured) == 2, measured
    assert "LOCAL_POSITION_NED" not in measured[0] and "ATTITUDE" in measured[0]
    assert "positions flowing" in measured[1] and "LOCAL_POSITION_NED" in measured[1]


@pytest.mark.network
def test_a_silent_tcp_connection_is_made_again(monkeypatch):
    import service.sources.pymavlink_source as ps

    monkeypatch.setattr(ps, "TCP_SILENCE_S", 0.6)

    async def go():
        veh = Vehicle()
        veh.sock.close()
        accepted = []

        async def serve(reader, writer):  # the first connection is accepted and never spoken to
            accepted.append(writer)
            if len(accepted) > 1:
                writer.write(veh.frame(veh.mav.heartbeat_encode(2, 12, 0, 0, 4)))
                writer.write(veh.frame(veh.mav.local_position_ned_encode(1000, 1.0, 0.0, 0.0, 0, 0, 0)))
                await writer.drain()
            await asyncio.sleep(5.0)

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        src = PymavlinkSource(parse_connect(f"tcpout://127.0.0.1:{port}"), reconnect_s=0.1, rate_report_s=0.1)
        await src.open()
        items = []
        try:
            while not any(isinstance(i, PositionSample) for i in items):
                items.append((await asyncio.wait_for(src.__anext__(), 5.0)).item)
        finally:
            await src.close()
            for w in accepted:
                w.close()
            server.close()
        return len(accepted), [i.text for i in items if isinstance(i, LinkEvent) and i.kind == "link"]

    n, links = asyncio.run(go())
    assert n == 2
    assert any("silent for" in t and "reconnecting" in t for t in links), links


@pytest.mark.network
def test_a_vehicle_heard_without_telemetry_is_asked_for_its_rates_again(monkeypatch):
    """A firmware booted again streams only its heartbeat until asked: heartbeats alone do not
    count as telemetry, so the rates are asked for again (at most every SILENCE_REREQUEST_S)."""
    import service.sources.pymavlink_source as ps

    monkeypatch.setattr(ps, "SILENCE_REREQUEST_S", 0.4)
    local = free_udp_port()

    async def go():
        veh = Vehicle()
        src = PymavlinkSource(parse_connect(f"udpout://127.0.0.1:{veh.port}"), local_port=local,
                              rates_hz={"LOCAL_POSITION_NED": 30.0}, rate_report_s=0.2, landed_state_hz=0.0,
                              heartbeat_s=0.1)
        await src.open()
        loop = asyncio.get_running_loop()
        send = lambda m: loop.sock_sendto(veh.sock, veh.frame(m), ("127.0.0.1", local))
        requests = []
        try:
            t_end = loop.time() + 2.0
            k = 0
            while loop.time() < t_end:
                k += 1
                if k < 5:  # telemetry at first, then the heartbeat only (a reboot before the rates are asked again)
                    await send(veh.mav.local_position_ned_encode(1000 + 20 * k, 1.0, 2.0, -3.0, 0, 0, 0))
                await send(veh.mav.heartbeat_encode(2, 12, 0, 0, 4))
                try:
                    for m in (await veh.recv(0.1))[0]:
                        if m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                            requests.append(loop.time())
                            await send(veh.mav.command_ack_encode(m.command, 0, 0, 0, 255, 191))
                except TimeoutError:
                    pass
        finally:
            await src.close()
        items = []
        while not src.queue.empty():
            items.append(src.queue.get_nowait().item)
        return requests, [i.text for i in items if isinstance(i, LinkEvent) and i.kind == "rates requested"]

    requests, texts = asyncio.run(go())
    assert texts[0].startswith("(first contact)")
    assert any("no telemetry for 0.4 s" in t for t in texts[1:]), texts
    assert 2 <= len(requests) <= 1 + 2.0 / 0.4 + 1, requests  # asked again, but not at every heartbeat


def test_mavsdk_matched_positions_whose_raw_frame_never_came_are_dropped_not_timed_by_the_receiver(monkeypatch):
    """MAVSDK drops callbacks a slow Python side does not take ("a subscriber is not keeping up"):
    a telemetry position whose raw LOCAL_POSITION_NED never came has no autopilot time. While the raw
    stream flows it is dropped (counted); timed by the receiver clock among exactly timed neighbours it
    went back and forth by a second (PX4 at 5x: two false reboots). With no raw stream at all the
    receiver clock is the fallback, as before."""
    import service.sources.mavsdk_source as M

    async def go(raw_flows: bool):
        src = M.MavsdkSource(parse_connect("udpout://127.0.0.1:9"))
        src._sysid = 1
        src._decode("HEARTBEAT", {"autopilot": M.MAV_AUTOPILOT_PX4, "base_mode": 128}, 0)  # the vehicle
        src._clock.add(time_now := 100.0, 5.0)  # the attitude stream's offset: autopilot = receipt - 95 s
        clock = [time_now]
        monkeypatch.setattr(M.time, "monotonic", lambda: clock[0])
        if raw_flows:
            src._on_local_position({"x": 1.0, "y": 2.0, "z": -3.0, "time_boot_ms": 5000}, 0)
        src._pending.append(((9.0, 9.0, -9.0), {"x": 9.0, "y": 9.0, "z": -9.0},
                             {"vx": 0.0, "vy": 0.0, "vz": 0.0}, 0, clock[0]))
        clock[0] += M.MATCH_WAIT_S + 0.01
        src._flush_pending()
        out = []
        while not src.queue.empty():
            out.append(src.queue.get_nowait().item)
        return src, [s for s in out if isinstance(s, PositionSample)]

    src, pos = asyncio.run(go(True))
    assert pos == [] and src.counts["positions dropped (their raw frame never came: MAVSDK dropped it)"] == 1
    src, pos = asyncio.run(go(False))
    assert len(pos) == 1 and src.counts["positions timed by the receiver clock (no raw match)"] == 1
    assert abs(pos[0].t_s - 5.0) < 0.02  # the receipt mapped onto the autopilot clock
