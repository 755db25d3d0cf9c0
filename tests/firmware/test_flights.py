"""The firmware harness's pure parts: flight plans become feasible, continuous trajectories, and the
grid asks for the link rates it names."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pi_tools.firmware.flights import ACCEL_MPS2, PLANS, Figure8, Hover, Leg, Plan, Trajectory
from pi_tools.firmware.grid import GRID, QUICK, select


def sample(traj: Trajectory, dt: float = 0.01):
    t = np.arange(0.0, traj.duration_s + 1.0, dt)
    sps = [traj.at(x) for x in t]
    return t, np.array([s.pos for s in sps]), np.array([s.vel for s in sps]), np.array([s.acc for s in sps])


@pytest.mark.parametrize("name", sorted(PLANS))
def test_every_plan_is_continuous_and_consistent(name):
    traj = Trajectory(PLANS[name])
    t, p, v, a = sample(traj)
    dt = np.diff(t)[:, None]
    # the position is continuous and the velocity is its derivative (to the step's accuracy)
    assert np.max(np.abs(np.diff(p, axis=0))) < 15.0 * 0.01 + 1e-6
    fd = np.diff(p, axis=0) / dt
    assert np.sqrt(np.mean((fd - 0.5 * (v[1:] + v[:-1])) ** 2)) < 0.02
    # the acceleration stays within the profile's limit plus the figure-8's centripetal part
    seg_speeds = [s.speed_mps for s in PLANS[name].segments if isinstance(s, Figure8)]
    radii = [s.radius_m for s in PLANS[name].segments if isinstance(s, Figure8)]
    bound = ACCEL_MPS2 + max((s * s / r for s, r in zip(seg_speeds, radii)), default=0.0)
    assert np.linalg.norm(a, axis=1).max() < 1.25 * bound
    # the flight starts and ends at rest, and reaches its plan's top speed
    assert np.linalg.norm(v[0]) == 0.0 and np.linalg.norm(v[-1]) == 0.0
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(PLANS[name].max_speed_mps, rel=0.02)


def test_legs_end_where_they_say_and_a_figure8_comes_back():
    plan = Plan("t", 5.0, (Leg(north=10.0, speed_mps=2.0), Hover(1.0), Figure8(radius_m=8.0, speed_mps=3.0),
                           Leg(east=-4.0, down=2.0, speed_mps=1.0)))
    traj = Trajectory(plan)
    ends = [p[1] for p in traj.pieces]
    assert traj.at(ends[0]).pos == pytest.approx([10.0, 0.0, 0.0], abs=1e-9)
    assert traj.at(ends[2]).pos == pytest.approx([10.0, 0.0, 0.0], abs=0.05)  # the figure-8 returns to its crossing
    assert traj.at(traj.duration_s + 5.0).pos == pytest.approx([10.0, -4.0, 2.0], abs=1e-9)
    # the figure-8's tips are 3 radii from the crossing, and it heads along the path
    t = np.linspace(ends[1], ends[2], 400)
    ne = np.array([traj.at(x).pos[:2] for x in t]) - [10.0, 0.0]
    assert np.abs(ne[:, 0]).max() == pytest.approx(3 * 8.0, abs=0.05)
    mid = traj.at(0.5 * (ends[1] + ends[2]) + 0.3)
    assert math.atan2(mid.vel[1], mid.vel[0]) == pytest.approx(mid.yaw, abs=0.05)
    # a leg faces along itself
    assert traj.at(0.5 * ends[0]).yaw == pytest.approx(0.0)
    assert traj.at(traj.duration_s - 0.5).yaw == pytest.approx(-math.pi / 2)


def test_the_grid_covers_what_it_says_and_asks_for_its_link_rates():
    names = [v.name for v in GRID]
    assert len(set(names)) == len(names)
    ap = [v for v in GRID if v.firmware == "ardupilot"]
    assert {v.frame for v in ap} == {"+", "x", "hexa", "octa"}
    muls = sorted(v.params["SIM_ENGINE_MUL"] for v in ap if "SIM_ENGINE_MUL" in v.params)
    assert muls[0] <= 0.65 and muls[-1] >= 1.5
    assert any("SIM_WIND_TURB" in v.params for v in ap) and any("SIM_GPS_NOISE" in v.params for v in ap)
    assert {v.link_hz for v in GRID} >= {1.0, 2.0, 5.0, 10.0}
    slow = next(v for v in GRID if v.firmware == "px4" and v.link_hz == 2.0)
    r = slow.rates()
    assert r["LOCAL_POSITION_NED"] == 2.0 and r["ATTITUDE_QUATERNION"] == 10.0 and r["ATTITUDE"] == -1.0
    assert next(v for v in GRID if v.name == "ardupilot-quad+").rates()["LOCAL_POSITION_NED"] == 20.0
    assert next(v for v in GRID if v.name == "ardupilot-link-1hz").rates()["ATTITUDE_QUATERNION"] == 5.0
    assert [v.firmware for v in select(quick=True)] == [v.firmware for v in QUICK]
    assert all(v.firmware == "px4" for v in select(firmware="px4"))
    with pytest.raises(KeyError, match="unknown variation"):
        select(names=["nope"])
