"""Mission upload over real MAVLink 2 on UDP loopback, against a simulated vehicle."""

from __future__ import annotations

import socket

import pytest

from coalition_fleet.mavlink import UploadError, connect, mav, mission_for, upload
from coalition_fleet.vehicle import SimulatedVehicle

LOCATION = {"lat": 33.7756, "lon": -84.3963, "alt": 10.0}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def link():
    def make(**kw):
        port = free_udp_port()
        v = SimulatedVehicle(port, system=7, component=1, **kw).start()
        made.append(v)
        return v, connect(f"udpout:127.0.0.1:{port}")
    made = []
    yield make
    for v in made:
        v.close()


def test_a_unit_receives_exactly_the_mission_for_its_task(link):
    vehicle, conn = link()
    items = mission_for(LOCATION)
    assert upload(conn, items, 7, 1) == mav.MAV_MISSION_ACCEPTED
    assert [i.command for i in vehicle.mission] == [
        mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME]
    for got, sent in zip(vehicle.mission, items):
        assert got.lat == pytest.approx(sent.lat, abs=1e-7)
        assert got.lon == pytest.approx(sent.lon, abs=1e-7) and got.alt == sent.alt
    # reassignment replaces it; release clears it
    other = mission_for({"lat": 33.7761, "lon": -84.397, "alt": 15.0})
    assert upload(conn, other, 7, 1) == mav.MAV_MISSION_ACCEPTED
    assert vehicle.mission[1].alt == 15.0 and vehicle.uploads == 2
    assert upload(conn, mission_for(None), 7, 1) == mav.MAV_MISSION_ACCEPTED
    assert vehicle.mission == []


def test_dropped_packets_are_recovered_by_re_requests(link):
    vehicle, conn = link(drop=0.3, seed=3)
    assert upload(conn, mission_for(LOCATION), 7, 1, timeout_s=0.5, retries=20) == \
        mav.MAV_MISSION_ACCEPTED
    assert len(vehicle.mission) == 3


def test_a_refused_mission_is_reported_and_a_silent_vehicle_detected(link):
    vehicle, conn = link(refuse=True)
    assert upload(conn, mission_for(LOCATION), 7, 1) == mav.MAV_MISSION_DENIED
    silent, conn2 = link()
    silent.silent = True
    with pytest.raises(UploadError, match="did not answer"):
        upload(conn2, mission_for(LOCATION), 7, 1, timeout_s=0.2, retries=2)
