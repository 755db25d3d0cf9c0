"""Real autopilots' messages read right (issue 18): truth without a time of its own (ArduPilot's
SIM_STATE, PX4 1.15's HIL_STATE_QUATERNION with time_usec 0) timed by its arrival, mapped onto the
autopilot clock through the timed frames beside it, at speed factors 1 and 5, the same live and
in a tlog replay; SIM_STATE preferred over SIMSTATE; ArduPilot's ATTITUDE_TARGET thrust (before
angle boost, negative on the ground) read as the motors' collective."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from service.decode import MavlinkDecoder, ardupilot_collective
from service.replay.run import replay_file
from service.replay.tlog_reader import TlogSource
from service.samples import GroundTruth, ThrustSample
from sitl_plant.tlog import TlogWriter

ARDUPILOT, PX4 = 3, 12
T0_US = 1_797_000_000_000_000  # the recorder's wall clock at the first frame
HOME = (-35.363261, 149.165230, 584.0)


def truth_v(t: float) -> tuple[float, float, float]:
    """The simulator's velocity at autopilot time t (what SIM_STATE / HIL carry)."""
    return math.sin(0.5 * t), math.cos(0.3 * t), 0.2 * math.sin(t)


def stream(autopilot: int, speed: float, seconds: float = 30.0, seed: int = 0):
    """(arrival µs, message) of a simulated link: bursts every 20 ms of autopilot time (ATTITUDE,
    every 5th a LOCAL_POSITION_NED) sharing one arrival, and the truth 7 ms of autopilot time after
    each second burst in a datagram of its own, each delayed 0.2-1.2 ms of wall time (independent).
    The truth messages carry no time; their true autopilot times are returned beside them."""
    rng = np.random.default_rng(seed)
    out: list[tuple[int, object]] = []
    truth_t: list[float] = []
    t_boot = 40.0  # the autopilot's clock when the link starts

    def at(t: float) -> int:  # the arrival of something sent at autopilot time t
        return T0_US + int(round(((t - t_boot) / speed + rng.uniform(0.2e-3, 1.2e-3)) * 1e6))

    out.append((T0_US, mav2.MAVLink_heartbeat_message(2, autopilot, 81, 0, 3, 3)))
    out.append((T0_US, mav2.MAVLink_home_position_message(int(HOME[0] * 1e7), int(HOME[1] * 1e7),
                                                          int(HOME[2] * 1e3), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)))
    for k in range(int(seconds / 0.02)):
        t = t_boot + 0.02 * k
        a = at(t)
        out.append((a, mav2.MAVLink_attitude_message(int(round(t * 1e3)), 0.01, -0.02, 0.3, 0, 0, 0)))
        if k % 5 == 0:
            out.append((a, mav2.MAVLink_local_position_ned_message(int(round(t * 1e3)), 0.1 * t, 0, -5, 0.1, 0, 0)))
        if k % 2 == 0:
            tt = t + 0.007
            vn, ve, vd = truth_v(tt)
            if autopilot == ARDUPILOT:
                msg = mav2.MAVLink_sim_state_message(1, 0, 0, 0, 0, 0, 0, 0, 0, -9.8, 0, 0, 0, HOME[0] * 1e7,
                                                     HOME[1] * 1e7, HOME[2] + 5.0, 0, 0, vn, ve, vd,
                                                     int(HOME[0] * 1e7), int(HOME[1] * 1e7))
            else:
                msg = mav2.MAVLink_hil_state_quaternion_message(0, [1, 0, 0, 0], 0, 0, 0, int(HOME[0] * 1e7),
                                                                int(HOME[1] * 1e7), int((HOME[2] + 5) * 1e3),
                                                                int(round(vn * 100)), int(round(ve * 100)),
                                                                int(round(vd * 100)), 0, 0, 0, 0, 0)
            out.append((at(tt), msg))
            truth_t.append(tt)
    out.sort(key=lambda r: r[0])  # the receiver sees them in arrival order
    return out, np.array(truth_t)


def _frames(items) -> list[tuple[int, bytes]]:
    link = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = []
    for us, msg in items:
        recs.append((us, msg.pack(link)))
        link.seq = (link.seq + 1) % 256
    return recs


def live_truth(recs) -> tuple[list[GroundTruth], MavlinkDecoder]:
    """The frames through the live path's decoder, one message at a time with its arrival."""
    dec, parser, out = MavlinkDecoder(), mav2.MAVLink(None), []
    for us, frame in recs:
        for msg in parser.parse_buffer(frame) or []:
            s = dec.decode(msg, us * 1e-6)
            if isinstance(s, GroundTruth):
                out.append(s)
    return out, dec


@pytest.mark.parametrize("autopilot", [ARDUPILOT, PX4])
@pytest.mark.parametrize("speed", [1.0, 5.0])
def test_untimed_truth_is_timed_by_its_arrival(autopilot, speed, tmp_path):
    recs = _frames(stream(autopilot, speed)[0])
    truth_t = stream(autopilot, speed)[1]
    got, dec = live_truth(recs)
    t = np.array([g.t_s for g in got])
    assert len(t) == len(truth_t)  # none before the first timed message: that burst came first
    err = t - truth_t
    # once the clock rate is measured (0.2 s of arrivals), the mapping's error is the two arrival
    # delays' difference (at most 1 ms of wall time) times the speed; before, at most the 7 ms gap
    rated = (truth_t - truth_t[0]) / speed > 0.25
    assert np.abs(err[rated]).max() < speed * 1.05e-3 + 1e-4, np.abs(err[rated]).max()
    assert np.abs(err).max() < 0.007
    assert dec.clock_rate == pytest.approx(speed, rel=2e-3)
    assert dec.truth_source == ("SIM_STATE" if autopilot == ARDUPILOT else "HIL_STATE_QUATERNION")
    # the truth is the message's: velocity (and the position about HOME_POSITION)
    v = np.array([g.vel_ned for g in got])
    ref = np.array([truth_v(x) for x in truth_t])
    assert np.abs(v - ref).max() < (1e-6 if autopilot == ARDUPILOT else 0.0051)
    assert got[0].pos_ned is not None and got[0].pos_ned[2] == pytest.approx(-5.0, abs=1e-3)
    # the rule it replaced (the latest timed message's time, as without arrival times) is off by the
    # 7 ms between them
    old = MavlinkDecoder()
    parser = mav2.MAVLink(None)
    old_t = [s.t_s for _, f in recs for m in parser.parse_buffer(f) or []
             if isinstance(s := old.decode(m), GroundTruth)]
    old_err = np.array(old_t) - truth_t
    assert np.sqrt(np.mean(err ** 2)) < 0.5 * np.sqrt(np.mean(old_err ** 2)), (err.std(), old_err.mean())

    # the same frames as a tlog (the recorder's stamps are the arrivals): the very same truth
    path = tmp_path / "link.tlog"
    with TlogWriter(path) as w:
        for us, frame in recs:
            w.write(us, frame)
    for fast in (True, False):
        src = TlogSource(path, fast=fast)
        replayed = [s for s in src if isinstance(s, GroundTruth)]
        assert [s.t_s for s in replayed] == [g.t_s for g in got]
        assert src.finish()["truth"] is None and src.stats.truth_source == dec.truth_source


def test_time_usec_is_used_when_there_is_one_and_the_map_restarts_at_a_reboot():
    dec, link = MavlinkDecoder(), mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    def send(msg, us):
        return dec.decode(mav2.MAVLink(None).decode(bytearray(msg.pack(link))), us * 1e-6)

    hil = lambda usec: mav2.MAVLink_hil_state_quaternion_message(usec, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, 100, 0, 0,
                                                                  0, 0, 0, 0, 0)
    send(mav2.MAVLink_heartbeat_message(2, PX4, 0, 0, 3, 3), 0)
    assert send(hil(0), 1000) is None  # untimed, before any timed message: counted, not guessed
    assert dec.ignored["HIL_STATE_QUATERNION: no time (time_usec 0) before the first timed message"] == 1
    for k in range(300):  # 3 s at 100 Hz, the autopilot 2x faster than the arrival clock
        send(mav2.MAVLink_attitude_message(60_000 + 20 * k, 0, 0, 0, 0, 0, 0), T0_US + 10_000 * k)
    assert dec.clock_rate == pytest.approx(2.0, rel=1e-6)  # (µs stamps of a 1.8e9 s wall clock)
    assert send(hil(61_234_567), T0_US + 3_000_000).t_s == 61.234567  # a real time_usec is the truth's time
    assert send(hil(0), T0_US + 2_995_000).t_s == pytest.approx(65.99, abs=1e-6)  # 5 ms after the last: 10 ms
    # a wait that is the receiver's (a stall, a TCP chunk held back): at most two steps of the timed
    # frames (20 ms each) past the latest, not 2 x 0.5 s
    assert send(hil(0), T0_US + 3_490_000).t_s == pytest.approx(65.98 + 0.04, abs=1e-6)
    for k in range(5):  # a reboot: the autopilot clock restarts, the map with it
        send(mav2.MAVLink_attitude_message(1000 + 20 * k, 0, 0, 0, 0, 0, 0), T0_US + 4_000_000 + 10_000 * k)
    assert send(hil(0), T0_US + 4_045_000).t_s == pytest.approx(1.09, abs=1e-6)
    # without an arrival time (a source that has none): the latest autopilot time
    assert send(hil(0), math.nan).t_s == pytest.approx(1.08)


def test_sim_state_is_preferred_over_simstate_in_replay(tmp_path):
    """An ArduPilot tlog with both: the truth is SIM_STATE's own velocity (vertical included), not
    SIMSTATE's differenced positions; without SIM_STATE, SIMSTATE as before."""
    items, _ = stream(ARDUPILOT, 5.0, seconds=20.0)
    extra = [(us + 1, mav2.MAVLink_simstate_message(0, 0, 0, 0, 0, 0, 0, 0, 0, int(HOME[0] * 1e7),
                                                     int(HOME[1] * 1e7 + 10 * k)))
             for k, (us, m) in enumerate(items) if m.get_type() == "SIM_STATE"]
    both = sorted(items + extra, key=lambda r: r[0])
    for name, recs in (("both", _frames(both)), ("simstate only", _frames([r for r in both
                                                                          if r[1].get_type() != "SIM_STATE"]))):
        path = tmp_path / f"{name}.tlog"
        with TlogWriter(path) as w:
            for us, frame in recs:
                w.write(us, frame)
        rep = replay_file(path)
        if name == "both":
            assert rep.truth_source == "SIM_STATE" and rep.rmse_vs_truth_mps is not None
        else:
            assert rep.truth_source.startswith("SIMSTATE")


def test_simstate_positions_take_the_latest_timed_frames_time(tmp_path):
    """SIMSTATE's positions are differenced into truth, so their relative times must be exact: each
    takes the time of the latest timed frame (sent in the same loop), never its arrival mapped past it
    (the recorder's jitter: on the public quadplane tlog it doubled the truth's noise)."""
    items, _ = stream(ARDUPILOT, 5.0, seconds=10.0)
    recs = [(us + 1, mav2.MAVLink_simstate_message(0, 0, 0, 0, 0, 0, 0, 0, 0, int(HOME[0] * 1e7),
                                                    int(HOME[1] * 1e7 + 10 * k)))
            for k, (us, m) in enumerate(items) if m.get_type() == "SIM_STATE"]
    recs = sorted(recs + [r for r in items if r[1].get_type() != "SIM_STATE"], key=lambda r: r[0])
    path = tmp_path / "simstate.tlog"
    with TlogWriter(path) as w:
        for us, frame in _frames(recs):
            w.write(us, frame)
    src = TlogSource(path)
    for _ in src:
        pass
    t = np.concatenate(src.simstate.t)
    assert len(t) > 200
    # the timed bursts are every 20 ms from 40 s; each SIMSTATE came 7 ms of autopilot time after one
    assert np.abs(t - 40.0 - np.round((t - 40.0) / 0.02) * 0.02).max() < 1e-9


# --- ArduPilot's ATTITUDE_TARGET -------------------------------------------------------------------
def q_tilt(deg: float, yaw_deg: float = 30.0) -> list[float]:
    """A target attitude: a yaw, then a roll of ``deg`` (the tilt), scalar first."""
    cy, sy = math.cos(math.radians(yaw_deg) / 2), math.sin(math.radians(yaw_deg) / 2)
    cr, sr = math.cos(math.radians(deg) / 2), math.sin(math.radians(deg) / 2)
    return [cy * cr, cy * sr, sy * sr, sy * cr]


def boosted(th: float, tilt_deg: float) -> float:
    """AC_AttitudeControl_Multi::get_throttle_boosted with the tilt's cosine, held to 0..1."""
    c = math.cos(math.radians(tilt_deg))
    return min(max(th, 0.0) * min(max(10 * c, 0), 1) / min(max(c, 0.1), 1), 1.0)


@pytest.mark.parametrize("thrust, tilt, expect", [
    (-5.960464477539063e-08, 0.0, 0.0),  # float zero on the ground, as ArduCopter 4.5.7 sends it
    (-0.0, 0.0, 0.0),
    (-0.1687524914741516, 5.0, 0.0),  # at a touchdown
    (0.39, 0.0, 0.39),  # hover, level
    (0.39, 20.0, boosted(0.39, 20.0)),  # leaning: the boost
    (0.39, 70.0, boosted(0.39, 70.0)),  # 1 / cos(70) = 2.9: held to 1
    (0.39, 86.0, boosted(0.39, 86.0)),  # past 84 degrees the inverted factor takes it down
    (0.506, 30.0, boosted(0.506, 30.0)),
])
def test_ardupilot_thrust_is_read_as_the_motors_collective(thrust, tilt, expect):
    q = q_tilt(tilt)
    n = math.sqrt(sum(v * v for v in q))
    cos_tilt = q[0] ** 2 + q[3] ** 2 - q[1] ** 2 - q[2] ** 2
    assert abs(n - 1) < 1e-12 and abs(cos_tilt - math.cos(math.radians(tilt))) < 1e-9
    assert ardupilot_collective(thrust, *q) == pytest.approx(expect, abs=1e-12)
    dec, link = MavlinkDecoder(), mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = lambda m: mav2.MAVLink(None).decode(bytearray(m.pack(link)))
    dec.decode(frame(mav2.MAVLink_heartbeat_message(2, ARDUPILOT, 81, 0, 3, 3)))
    s = dec.decode(frame(mav2.MAVLink_attitude_target_message(1234, 0, q, 0, 0, 0, thrust)))
    assert isinstance(s, ThrustSample) and s.t_s == 1.234 and s.thrust == pytest.approx(expect, abs=1e-7)
    assert not dec.ignored


def test_only_a_non_finite_ardupilot_thrust_is_rejected_and_px4_keeps_its_rule():
    link = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = lambda m: mav2.MAVLink(None).decode(bytearray(m.pack(link)))
    target = lambda th, q=(1.0, 0.0, 0.0, 0.0): frame(mav2.MAVLink_attitude_target_message(1000, 0, list(q), 0, 0,
                                                                                              0, th))
    ap = MavlinkDecoder()
    ap.decode(frame(mav2.MAVLink_heartbeat_message(2, ARDUPILOT, 81, 0, 3, 3)))
    assert ap.autopilot == ARDUPILOT
    assert ap.decode(target(math.nan)) is None and ap.decode(target(math.inf)) is None
    assert ap.decode(target(1.7)).thrust == 1.0  # held, as the motors hold it
    assert ap.decode(target(0.4, (0.0, 0.0, 0.0, 0.0))).thrust == pytest.approx(0.4, abs=1e-7)  # no usable q: no boost
    assert ap.ignored == {"ATTITUDE_TARGET: non-finite thrust": 2}
    px4 = MavlinkDecoder()
    px4.decode(frame(mav2.MAVLink_heartbeat_message(2, PX4, 81, 0, 3, 3)))
    q20 = q_tilt(20.0)
    assert px4.decode(target(0.39, q20)).thrust == pytest.approx(0.39)  # PX4's is the collective already
    assert px4.decode(target(-0.1)) is None and px4.decode(target(1.5)) is None
    assert px4.ignored == {"ATTITUDE_TARGET: thrust outside 0..1": 2}


def test_the_decoder_is_stateless_across_kinds_of_batches(tmp_path: Path):
    """Bulk (replay) and one-at-a-time (live) give the same ArduPilot thrust samples."""
    link = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = [(T0_US, mav2.MAVLink_heartbeat_message(2, ARDUPILOT, 81, 0, 3, 3).pack(link))]
    rng = np.random.default_rng(2)
    for k in range(400):
        link.seq = (link.seq + 1) % 256
        th = float(rng.choice([-5.960464477539063e-08, -0.0, rng.uniform(-0.17, 0.51)]))
        recs.append((T0_US + 20_000 * k, mav2.MAVLink_attitude_target_message(
            1000 + 20 * k, 0, q_tilt(float(rng.uniform(0, 40))), 0, 0, 0, th).pack(link)))
    path = tmp_path / "thrust.tlog"
    with TlogWriter(path) as w:
        for us, f in recs:
            w.write(us, f)
    fast = [s.thrust for s in TlogSource(path) if isinstance(s, ThrustSample)]
    plain = [s.thrust for s in TlogSource(path, fast=False) if isinstance(s, ThrustSample)]
    assert len(fast) == 400 and fast == plain and min(fast) == 0.0 and max(fast) <= 1.0
