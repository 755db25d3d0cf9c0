"""Security defaults: loopback-only listening sockets, one target vehicle, MAVLink 2 signing
(unsigned and wrongly signed frames rejected and counted), and no configuration from the link."""

from __future__ import annotations

import asyncio
import copy
import os
import socket
import time

import numpy as np
import psutil
import pytest
from faultproxy import free_udp_port, run_with
from pymavlink.dialects.v20 import common as mavlink2

from pi_tools.reliability.fuzz import IngestHarness, plant_frames
from service.sources.base import parse_connect
from service.sources.pymavlink_source import PymavlinkSource
from service.sources.signing import Signing, SigningKeyError, enable, load_key
from sitl_plant.links import open_link, parse_endpoint

LOCAL = {"127.0.0.1", "::1"}


@pytest.fixture(scope="module")
def frames():
    return plant_frames(15.0, seed=3)


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60.0))


def _own_listeners() -> list[tuple[str, str, int]]:
    out = []
    for c in psutil.Process().net_connections(kind="inet"):
        if c.type == socket.SOCK_DGRAM or c.status == psutil.CONN_LISTEN:
            out.append(("udp" if c.type == socket.SOCK_DGRAM else "tcp", c.laddr.ip, c.laddr.port))
    return out


# -- listening sockets bind loopback unless configured -----------------------------------------------
def test_default_endpoints_are_loopback():
    from service.service_config import SourceConfig

    assert parse_connect("udpin::14540").host == "127.0.0.1"
    assert parse_connect("udpin://:14540").host == "127.0.0.1"
    assert parse_connect(SourceConfig().connect).host == "127.0.0.1"  # the service's default
    for text in ("udpin::14550", "tcpin::5760", "udpin://:14550", "tcpin://:5760"):  # the plant's
        assert parse_endpoint(text).host == "127.0.0.1", text


@pytest.mark.network
def test_every_socket_of_daemon_and_plant_is_loopback():
    """While a daemon (udpin with no host, udpout to loopback) and plant links (udpin/tcpin with no
    host) are open, every UDP socket and TCP listener of this process is on loopback."""
    links = [open_link("udpin::0"), open_link("tcpin::0")]

    async def main():
        a = PymavlinkSource(parse_connect("udpin::0"), rates_hz={})
        b = PymavlinkSource(parse_connect(f"udpout:127.0.0.1:{free_udp_port()}"), rates_hz={}, local_port=0)
        await a.open()
        await b.open()
        try:
            return _own_listeners(), a.local_address, b.local_address
        finally:
            await a.close()
            await b.close()

    try:
        found, a_addr, b_addr = _run(main())
    finally:
        for link in links:
            link.close()
    assert a_addr[0] == "127.0.0.1" and b_addr[0] == "127.0.0.1"
    assert len(found) >= 4
    assert all(ip in LOCAL for _, ip, _ in found), found


@pytest.mark.network
def test_rerun_serve_binds_loopback_by_default():
    from service.rerun_mode import parse_rerun_mode
    from service.service_config import SinksConfig
    from service.sinks.rerun_sink import RerunSink

    assert SinksConfig().rerun == "off"
    assert parse_rerun_mode("serve") == ("serve", None)
    port = free_udp_port()  # a free number (TCP on it is free too in practice)
    before = {(p, ip, n) for p, ip, n in _own_listeners()}
    sink = RerunSink(f"serve::{port}")
    try:
        time.sleep(0.5)
        new = [x for x in _own_listeners() if x not in before]
        kids = [c for k in psutil.Process().children(recursive=True) for c in k.net_connections(kind="inet")
                if c.status == psutil.CONN_LISTEN]
        assert any(n == port for _, _, n in new), new
        assert all(ip in LOCAL for _, ip, _ in new), new
        assert all(c.laddr.ip in LOCAL for c in kids), kids
    finally:
        sink.close()


# -- only the target vehicle feeds the observer ---------------------------------------------------
def _intruder(frames, sysid=2) -> list[bytes]:
    """The same flight, re-sent as another vehicle (HEARTBEAT included: it claims to be a PX4 too)."""
    from faultproxy import _rewrite_sysid

    return [_rewrite_sysid(f, sysid) for f in frames]


@pytest.mark.slow
@pytest.mark.parametrize("target", [None, 1])
def test_other_systems_are_counted_and_ignored(frames, target):
    async def run(mixed):
        h = IngestHarness(target_system=target)
        h.keep = True
        for k, f in enumerate(frames):
            h.feed(f)
            if mixed and k > 5:  # after the target was heard: a second vehicle, shifted in time
                h.feed(other[(k * 7) % len(other)])
        h.close()
        return h

    other = _intruder(frames)
    alone, mixed = _run(run(False)), _run(run(True))
    assert len(alone.estimates) > 200
    assert [e.t_s for e in alone.estimates] == [e.t_s for e in mixed.estimates]
    assert all(np.array_equal(a.vel_ned, b.vel_ned) and np.array_equal(a.weights, b.weights)
               for a, b in zip(alone.estimates, mixed.estimates))
    assert mixed.src.decoder.target_system == 1
    assert mixed.src.ignored()["system 2 (not the target)"] >= len(frames) - 10


# -- signing -------------------------------------------------------------------------------------
@pytest.fixture
def keyfile(tmp_path):
    p = tmp_path / "link.key"
    p.write_bytes(os.urandom(32))
    p.chmod(0o600)
    return p


def test_key_file_must_be_private(tmp_path, keyfile):
    assert len(load_key(keyfile)) == 32
    keyfile.chmod(0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_key(keyfile)
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 31)
    short.chmod(0o600)
    with pytest.raises(SigningKeyError, match="32 raw bytes"):
        load_key(short)
    hexkey = tmp_path / "hex.key"
    hexkey.write_text(os.urandom(32).hex() + "\n")
    hexkey.chmod(0o600)
    assert len(load_key(hexkey)) == 32
    with pytest.raises(SigningKeyError):
        load_key(tmp_path / "missing.key")


def _signed(frames, key: bytes | None, link_id: int = 1) -> list[bytes]:
    """Re-pack the plant's frames, signed with ``key`` (None: unsigned)."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    if key is not None:
        Signing(key, link_id=link_id).apply(mav)
    parser = mavlink2.MAVLink(None)
    out = []
    for f in frames:
        for msg in parser.parse_buffer(f) or []:
            mav.seq, mav.srcSystem, mav.srcComponent = msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()
            out.append(msg.pack(mav))
    return out


def _through_signed_source(key: bytes, datagrams) -> IngestHarness:
    async def run():
        h = IngestHarness()
        enable(h.src, Signing(key))
        for d in datagrams:
            h.feed(d)
        h.close()
        return h

    return _run(run())


def test_signed_frames_are_accepted(frames, keyfile):
    key = load_key(keyfile)
    h = _through_signed_source(key, _signed(frames, key))
    c = h.src.signing_counts()
    assert c["signed frames accepted"] == len(frames)
    assert c["rejected: unsigned"] == 0 and c["rejected: bad signature"] == 0
    assert h.est.counts["estimates"] > 200


def test_unsigned_frames_are_rejected_and_counted(frames, keyfile):
    key = load_key(keyfile)
    h = _through_signed_source(key, _signed(frames, None))
    c = h.src.signing_counts()
    assert c["rejected: unsigned"] == len(frames) and c["signed frames accepted"] == 0
    assert h.est.counts["estimates"] == 0 and h.src.decoder.target_system is None
    assert h.src.counts["bad frames"] == len(frames)


def test_wrongly_signed_and_replayed_frames_are_rejected_and_counted(frames, keyfile):
    key = load_key(keyfile)
    wrong = _signed(frames[:500], os.urandom(32))
    good = _signed(frames[:500], key)
    h = _through_signed_source(key, wrong + good + good[:200])  # then a replay of signed frames
    c = h.src.signing_counts()
    assert c["rejected: bad signature"] == 500 + 200
    assert c["signed frames accepted"] == 500


def test_signing_survives_a_parser_reset(frames, keyfile):
    key = load_key(keyfile)

    async def run():
        h = IngestHarness()
        enable(h.src, Signing(key))
        h.src.mav = h.src._parser(1, 191)  # what _on_bytes does after a parser exception
        for d in _signed(frames[:100], None):
            h.feed(d)
        h.close()
        return h

    h = _run(run())
    assert h.src.mav.signing.secret_key == key
    assert h.src.signing_counts()["rejected: unsigned"] == 100


def test_outgoing_frames_are_signed(keyfile):
    src = PymavlinkSource(parse_connect("udpin::0"), rates_hz={})
    enable(src, Signing(load_key(keyfile)))
    buf = src.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(src.mav)
    assert buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED and len(buf) == 12 + 9 + 13


# -- nothing from the link changes the configuration --------------------------------------------------
def _commands(sysid: int, compid: int) -> list[bytes]:
    m = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    t, c = 1, 191
    msgs = [
        m.command_long_encode(t, c, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 1e6, 0, 0, 0, 0, 0),
        m.command_long_encode(t, c, mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 1, 0, 0, 0, 0, 0),
        m.command_long_encode(t, c, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
        m.command_long_encode(t, c, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0),
        m.command_int_encode(t, c, 0, mavlink2.MAV_CMD_DO_SET_MODE, 0, 0, 1, 6, 0, 0, 0, 0, 0),
        m.param_set_encode(t, c, b"MAV_SYS_ID", 7.0, 6),
        m.param_request_list_encode(t, c),
        m.set_mode_encode(t, 1, 6),
        m.setup_signing_encode(t, c, [0] * 32, 0),  # "disable signing"
        m.mission_clear_all_encode(t, c, 0),
        m.message_interval_encode(32, 1),
    ]
    out = []
    for msg in msgs:
        out.append(msg.pack(m))
        m.seq = (m.seq + 1) % 256
    return out


def _config(daemon) -> dict:
    src, est = daemon.source, daemon.estimator
    return copy.deepcopy({
        "endpoint": src.endpoint, "rates": dict(src.rates_hz), "target": src.decoder.target_system,
        "position_source": src.decoder.position_source, "own": src._own, "local_port": src.local_port,
        "flight": est.flight_config, "reboot_back_s": est.reboot_back_s, "stale": est.attitude_stale_s,
        "link_timeout_s": daemon.link_timeout_s, "sinks": [type(s).__name__ for s in daemon.sinks],
        "queue": src.queue.maxsize, "signing": src.mav.signing.secret_key,
        "weights_bounds": [b.tolist() for b in est.flight_config.bounds()],
    })


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.parametrize("signed", [False, True])
def test_commands_from_the_link_change_nothing(frames, tmp_path, signed):
    """COMMAND_LONG/COMMAND_INT (SET_MESSAGE_INTERVAL, reboot, set mode, request message), PARAM_SET,
    PARAM_REQUEST_LIST, SET_MODE, SETUP_SIGNING, MISSION_CLEAR_ALL at the daemon, from the vehicle
    and from a GCS id: the configuration is the same after, and nothing answers them."""
    key = os.urandom(32)
    dport = free_udp_port()
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(0.05)
    data = _signed(frames, key) if signed else list(frames)
    hostile = _commands(1, 1) + _commands(255, 190)
    if signed:
        # signed by other links (a stream's timestamps only go forward)
        half = len(hostile) // 2
        hostile = _signed(hostile[:half], key, link_id=2) + _signed(hostile[half:], key, link_id=3)
    snap = {}
    answers = []

    def script():
        for k, f in enumerate(data):
            peer.sendto(f, ("127.0.0.1", dport))
            if k == 100:  # the vehicle and its position source are known: that state is fixed too
                time.sleep(0.3)
                snap["before"] = _config(holder["daemon"])
            if k % 200 == 100:
                for h in hostile:
                    peer.sendto(h, ("127.0.0.1", dport))
            if k % 50 == 0:
                time.sleep(0.005)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            try:
                answers.append(peer.recv(65535))
            except TimeoutError:
                pass

    holder = {}
    import faultproxy

    orig = faultproxy.Daemon

    class Capturing(orig):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            holder["daemon"] = self
            if signed:
                enable(self.source, Signing(key))

    faultproxy.Daemon = Capturing
    try:
        daemon, _summary, sink = run_with(script, dport, timeout_s=60.0)
    finally:
        faultproxy.Daemon = orig
        peer.close()
    assert snap["before"] == _config(daemon)
    # the stream flowed through it all: the positions that arrived (UDP may drop some on a loaded
    # machine, counted against what came) were estimated
    got = daemon.samples["PositionSample"]
    assert got > 50 and len(sink.estimates) >= 0.9 * got, (len(sink.estimates), got)
    parser = mavlink2.MAVLink(None)
    if signed:
        Signing(key).apply(parser)
    msgs = [m for a in answers for m in (parser.parse_buffer(a) or [])]
    # the daemon's own request for the land detector is the one command it sends (to the vehicle)
    ours = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
            and m.param1 == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE and m.target_system == 1]
    names = {m.get_type() for m in msgs if m not in ours}
    assert names <= {"HEARTBEAT"}, names  # no COMMAND_ACK, PARAM_VALUE, ...


def test_run_refuses_a_readable_signing_key_with_a_clear_error(tmp_path, capsys):
    from service.cli import main

    key = tmp_path / "link.key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o644)
    rc = main(["run", "--signing-key", str(key), "--duration", "1", "--rerun", "off"])
    err = capsys.readouterr().err
    assert rc == 2 and "source.signing_key" in err and "chmod 600" in err


def test_the_configured_key_signs_the_daemons_link(tmp_path):
    import dataclasses

    from service.daemon import build_source
    from service.service_config import ServiceConfig, SourceConfig

    key = tmp_path / "link.key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o600)
    cfg = ServiceConfig(source=SourceConfig(connect="udpin://127.0.0.1:0", signing_key=str(key)))
    src = build_source(cfg)
    assert src.mav.signing.secret_key == bytes(range(32))
    assert src.mav.signing.allow_unsigned_callback is not None
    assert not src.mav.signing.allow_unsigned_callback(src.mav, 0)  # unsigned frames refused
    assert "signing: rejected unsigned" in src.ignored() or any(k.startswith("signing") for k in src.ignored())
    plain = build_source(dataclasses.replace(cfg, source=SourceConfig(connect="udpin://127.0.0.1:0")))
    assert plain.mav.signing.secret_key is None
