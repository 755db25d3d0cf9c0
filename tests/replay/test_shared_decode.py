"""Live and replay share the telemetry rules: the same frames through the live source's decode path
(PymavlinkSource -> MavlinkDecoder, one message at a time) and through the tlog reader (bulk,
columns) give the same samples, bit for bit, and the same observer rows; the columnar Estimator
(push_columns) gives the per-sample one's rows and estimates on the plant's tlog and on the public
ArduPilot tlog; the reboot rule's streaming and array forms agree; the one CRC equals pymavlink's."""

from __future__ import annotations

import asyncio
import random
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2
from pymavlink.generator.mavcrc import x25crc

from service import epochs as E
from service import wire
from service.decode import FrameBatch, MavlinkDecoder
from service.estimates import EstimateColumns
from service.estimator import Estimator
from service.replay.tlog_reader import TlogSource
from service.samples import LandedState, PositionSample
from service.sources.base import LinkEvent, parse_connect
from service.sources.pymavlink_source import PymavlinkSource
from sitl_plant.cli import PlantOptions, PlantRunner
from sitl_plant.tlog import iter_tlog_frames

FIELDS = ("t_s", "vel_ned", "pos_ned", "meas_pos_ned", "weights", "residual", "innovation", "restarted", "ref_vel_ned",
          "physics_prob", "noise_std", "phase")


@pytest.fixture(scope="module")
def plant(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("shared")
    PlantRunner(PlantOptions(scenario="figure8", out="udpout:127.0.0.1:9", speed=0.0, duration_s=20.0, seed=11,
                             tlog=d / "plant.tlog", rates_hz={"EXTENDED_SYS_STATE": 2.0, "HOME_POSITION": 0.5})).run()
    return d / "plant.tlog"


def key(s) -> tuple:
    """A sample's type and exact values (arrays by their bytes)."""
    return (type(s).__name__,) + tuple(np.asarray(v, dtype=float).tobytes() if v is not None and not isinstance(v, str)
                                       else v for v in (getattr(s, f) for f in s.__slots__))


def live_samples(frames: list[bytes]) -> tuple[list, PymavlinkSource]:
    """Each frame as one datagram into a PymavlinkSource (never opened), its queue drained."""

    async def go():
        src = PymavlinkSource(parse_connect("udpin:127.0.0.1:0"), rates_hz={}, rate_report_s=3600.0,
                              queue_size=1 << 20, landed_state_hz=0.0)
        out = []
        try:
            for f in frames:
                src._on_datagram(f, ("127.0.0.1", 14555), 0)
                while not src.queue.empty():
                    item = src.queue.get_nowait().item
                    if not isinstance(item, LinkEvent):
                        out.append(item)
        finally:
            if src._rate_task is not None:
                src._rate_task.cancel()
        return out, src

    return asyncio.run(go())


def test_live_source_and_replay_reader_give_the_same_samples_and_rows(plant):
    frames = [f for _, f in iter_tlog_frames(plant)]
    live, src = live_samples(frames)
    replay = list(TlogSource(plant))
    kinds = {type(s).__name__ for s in replay}
    assert {"PositionSample", "AttitudeSample", "ThrustSample", "GroundTruth", "LandedState"} <= kinds
    assert [key(s) for s in live] == [key(s) for s in replay]  # bit for bit, in the same order
    assert any(isinstance(s, LandedState) and s.landed is False for s in replay)
    assert src.decoder.target_system == 1 and src.decoder.origin is not None  # HOME_POSITION was read
    a, b = Estimator(deferred=True), Estimator(deferred=True)
    for s in live:
        a.push(s)
    for cols in TlogSource(plant).batches():
        b.push_columns(cols)
    rows = [np.concatenate([q[i] for q in e._queue]) for e in (a, b) for i in (0, 1)]
    assert rows[0].shape[0] > 500 and np.array_equal(rows[0], rows[2]) and np.array_equal(rows[1], rows[3])
    assert a.counts == b.counts


def _estimates_per_sample(path: Path) -> tuple[EstimateColumns, Estimator]:
    est = Estimator()
    ests = [e for s in TlogSource(path, fast=False) if (e := est.push(s)) is not None]
    return EstimateColumns.concat(ests), est


def _estimates_columnar(path: Path, chunk: int = 1500) -> tuple[dict, Estimator]:
    est, out = Estimator(deferred=True), []
    for cols in TlogSource(path).batches():
        est.push_columns(cols)
        if est.queued >= chunk:
            out.append(est.flush())
    out.append(est.flush())
    return {f: np.concatenate([getattr(c, f) for c in out if c is not None]) for f in FIELDS}, est


def assert_columnar_equals_per_sample(path: Path) -> int:
    a, ea = _estimates_per_sample(path)
    b, eb = _estimates_columnar(path)
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), b[f], equal_nan=True), f
    assert {k: v for k, v in ea.counts.items() if v} == {k: v for k, v in eb.counts.items() if v}
    return len(a.t_s)


def test_columnar_estimator_equals_per_sample_on_the_plant_tlog(plant):
    assert assert_columnar_equals_per_sample(plant) > 500


def test_columnar_estimator_equals_per_sample_on_the_ardupilot_tlog(public_logs):
    n = assert_columnar_equals_per_sample(public_logs / "ardupilot_sitl_quadplane__simstate.tlog")
    assert n > 700  # with its stale sample, out-of-order ones and held values (tests/replay/test_replay_public_logs.py)


def test_columnar_policy_with_resets_in_one_batch(plant):
    """A reboot, a duplicate, an out-of-order sample and a source change inside one batch."""
    samples = list(TlogSource(plant))
    pos = [i for i, s in enumerate(samples) if isinstance(s, PositionSample)]
    k = pos[len(pos) // 2]
    s0 = samples[k]
    late = [PositionSample(s.t_s - 30.0, s.pos_ned, s.ref_vel_ned, s.source) for s in samples[k + 3:k + 300]
            if isinstance(s, PositionSample)]
    samples[k + 1:k + 1] = [s0, PositionSample(s0.t_s - 0.3, s0.pos_ned, None, s0.source)] + late
    samples.insert(pos[100], PositionSample(samples[pos[100]].t_s + 1e-4, np.zeros(3), None, "ODOMETRY", 3))
    one = Estimator()
    ests = [e for s in samples if (e := one.push(s)) is not None]
    from service.sample_columns import SampleColumns

    cols = Estimator(deferred=True)
    cols.push_columns(SampleColumns.from_samples(samples))
    b = cols.flush()
    a = EstimateColumns.concat(ests)
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
    assert one.counts == cols.counts
    assert one.counts["reset: time went back (reboot)"] == 1 and one.counts["reset: position source changed"] == 2


# --- the reboot rule --------------------------------------------------------------------------------
def test_reboot_rule_streaming_equals_the_array_form():
    r = random.Random(3)
    t, x = [], 100.0
    for _ in range(3000):
        u = r.random()
        x = x - r.choice([0.3, 1.0, 2.0, 50.0]) if u < 0.05 else x if u < 0.08 else x + r.uniform(0.001, 0.05)
        t.append(x)
    for back_s, confirm in ((1.0, 3), (1.0, 1), (0.0, 1), (0.5, 5)):
        det = E.RebootDetector(back_s, confirm)
        stream = [det.see(v) for v in t]
        verdict, epoch = E.classify(np.array(t), back_s, confirm)
        assert stream == verdict.tolist()
        assert epoch.tolist() == np.cumsum(verdict == E.REBOOT).tolist()
    v, _ = E.classify(np.array([10.0, 10.0, 9.5, 8.0, 8.1, 11.0, 5.0, 5.1, 5.2]), 1.0, 3)
    assert v.tolist() == [E.NEXT, E.DUPLICATE, E.OUT_OF_ORDER, E.STALE, E.STALE, E.NEXT, E.STALE, E.STALE, E.REBOOT]
    assert E.epochs(np.array([1.0, 2.0, 0.5, 0.6, 3.0]), 0.0).tolist() == [0, 0, 1, 1, 1]


# --- the wire ---------------------------------------------------------------------------------------
def test_the_crc_is_pymavlinks_and_fix_crc_repairs_a_frame(plant):
    r = np.random.default_rng(0)
    for n in (0, 1, 7, 64, 300):
        b = r.integers(0, 256, n).astype(np.uint8)
        assert wire.x25(b, 0, n, 77) == x25crc(bytes(b) + bytes([77])).crc
    frames = [f for _, f in iter_tlog_frames(plant)][:300]
    assert all(wire.crc_ok(f) and wire.frame_len(f) == len(f) for f in frames)
    parser = mav2.MAVLink(None)
    for f in frames[:50]:
        g = bytearray(f)
        g[12] ^= 0x55
        assert not wire.crc_ok(g)
        assert wire.crc_ok(wire.fix_crc(g)) and parser.decode(bytearray(g)).get_type() == wire.ID_NAMES.get(
            wire.frame_msgid(g), parser.decode(bytearray(g)).get_type())


def test_mavsdk_values_take_the_same_rules():
    """A source without MAVLink frames (MAVSDK) builds records of the same messages: the same rule
    rejects a non-unit quaternion, a thrust out of range, and stamps the land detector."""
    dec = MavlinkDecoder(target_system=1, position_source="LOCAL_POSITION_NED")
    run = lambda name, fields, t=np.nan: dec.decode_frames(FrameBatch.of(1, name, fields, t)).to_samples()
    assert run("EXTENDED_SYS_STATE", {"landed_state": 2}) == []  # no autopilot time yet: held
    q = run("ATTITUDE_QUATERNION", {"q1": 0.0, "q2": 0.0, "q3": 0.0, "q4": 1.5}, 1.5)[0]
    assert q.t_s == 1.5 and q.quat_wxyz.tolist() == [0.0, 0.0, 0.0, 1.0]
    assert run("ATTITUDE_QUATERNION", {"q1": 3.0}, 1.6) == []
    assert run("ATTITUDE_TARGET", {"time_boot_ms": 1700, "thrust": 1.5}) == []
    p = run("LOCAL_POSITION_NED", {"x": 1.0, "y": 2.0, "z": -3.0, "vx": np.nan}, 1.8)[0]
    assert p.t_s == 1.8 and p.pos_ned.tolist() == [1.0, 2.0, -3.0] and p.ref_vel_ned is None
    assert run("HEARTBEAT", {"autopilot": 12, "base_mode": 128}) == [LandedState(1.8, False, True)]
    assert dec.ignored == {"ATTITUDE_QUATERNION: not a unit quaternion": 1, "ATTITUDE_TARGET: thrust outside 0..1": 1}


def test_a_rejected_frame_sets_no_clock():
    """A frame whose values its rule rejects (a NaN position, a NaN thrust) is as suspect in its time:
    it must not become the time of the next LandedState. (A relay's NaN position timed 14.6 s ahead
    stamped the next EXTENDED_SYS_STATE with it; the source took the clock's jump back for a reboot.)"""
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    sent = [mav.heartbeat_encode(2, 12, 128 | 1, 0, 4, 3),  # a PX4 quadrotor, armed
            mav.attitude_encode(5000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            mav.local_position_ned_encode(20000, float("nan"), 0.0, -5.0, 0.0, 0.0, 0.0),
            mav.attitude_target_encode(30000, 0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, float("nan")),
            mav.extended_sys_state_encode(0, 2)]
    parser = mav2.MAVLink(None)
    frames = [parser.parse_char(m.pack(mav)) for m in sent]
    dec = MavlinkDecoder()
    out = [dec.decode(f) for f in frames]
    assert out[2] is None and out[3] is None  # both rejected (counted)
    landed = out[4]
    assert isinstance(landed, LandedState) and landed.landed is False and landed.armed is True
    assert landed.t_s == 5.0, landed
    assert dec.time_s == 5.0
