"""The MAVLink mission protocol over real MAVLink 2 on UDP loopback: our ground-station side
against the simulated autopilot (the coordinator's bridge: test_aerial.py)."""

from __future__ import annotations

import socket
import time

import pytest

from coalition_fleet.mavlink.mission import (
    UploadError,
    check_endpoint,
    clear,
    connect,
    mav,
    mission_for,
    upload,
)
from coalition_fleet.simulation.vehicle import SimulatedVehicle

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


@pytest.mark.slow
def test_dropped_packets_are_recovered_by_re_requests(link):
    vehicle, conn = link(drop=0.3, seed=3)
    for _ in range(3):  # a lost final ACK is recovered too (the vehicle acknowledges again)
        assert upload(conn, mission_for(LOCATION), 7, 1, timeout_s=0.5, retries=20) == \
            mav.MAV_MISSION_ACCEPTED
        assert len(vehicle.mission) == 3
    assert clear(conn, 7, 1, timeout_s=0.5, retries=20) == mav.MAV_MISSION_ACCEPTED
    assert vehicle.mission == [] and vehicle.clears == 1


def test_the_deprecated_mission_request_is_answered_with_items_int(link):
    vehicle, conn = link(legacy=True)
    assert upload(conn, mission_for(LOCATION), 7, 1) == mav.MAV_MISSION_ACCEPTED
    assert [i.command for i in vehicle.mission][0] == mav.MAV_CMD_NAV_TAKEOFF


def test_a_vehicle_flies_its_mission_reporting_current_and_reached_items(link):
    vehicle, conn = link(item_s=0.1)
    assert upload(conn, mission_for(LOCATION), 7, 1) == mav.MAV_MISSION_ACCEPTED
    seen = {"MISSION_CURRENT": set(), "MISSION_ITEM_REACHED": set()}
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and len(seen["MISSION_ITEM_REACHED"]) < 3:
        m = conn.recv_match(type=list(seen), blocking=True, timeout=0.2)
        if m is not None:
            seen[m.get_type()].add(int(m.seq))
    assert seen == {"MISSION_CURRENT": {0, 1, 2}, "MISSION_ITEM_REACHED": {0, 1, 2}}
    assert vehicle.reached == [0, 1, 2]


@pytest.mark.parametrize("endpoint", ["file:/etc/passwd", "udpout:127.0.0.1:0", "tcp:a b:1",
                                      "udpout:127.0.0.1:99999", 7])
def test_endpoints_other_than_udp_or_tcp_host_port_are_refused(endpoint):
    with pytest.raises(ValueError, match="not udpin|udpout|udp|tcp:host:port"):
        check_endpoint(endpoint)
    assert check_endpoint("127.0.0.1:14550") == "udpout:127.0.0.1:14550"


def test_a_refused_mission_is_reported_and_a_silent_vehicle_detected(link):
    vehicle, conn = link(refuse=True)
    assert upload(conn, mission_for(LOCATION), 7, 1) == mav.MAV_MISSION_DENIED
    silent, conn2 = link()
    silent.silent = True
    with pytest.raises(UploadError, match="did not answer"):
        upload(conn2, mission_for(LOCATION), 7, 1, timeout_s=0.2, retries=2)


def test_a_late_ack_of_an_earlier_upload_is_not_taken_for_this_one():
    """A scripted vehicle (real MAVLink on UDP) sends a stale MISSION_ACK first."""
    import threading

    from coalition_fleet.mavlink.mission import GCS_COMPONENT, GCS_SYSTEM, mavutil

    port = free_udp_port()
    vehicle = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=7,
                                         source_component=1, dialect="common")
    conn = connect(f"udpout:127.0.0.1:{port}")
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(code=upload(conn, mission_for(LOCATION), 7, 1,
                                                               timeout_s=1.0)))
    t.start()
    try:
        assert vehicle.recv_match(type="MISSION_COUNT", blocking=True, timeout=5).count == 3
        ack = vehicle.mav.mission_ack_send
        ack(GCS_SYSTEM, GCS_COMPONENT, mav.MAV_MISSION_ACCEPTED, 0)  # the previous upload's
        got = []
        for seq in range(3):
            vehicle.mav.mission_request_int_send(GCS_SYSTEM, GCS_COMPONENT, seq, 0)
            item = vehicle.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=5)
            got.append(None if item is None else item.seq)
        ack(GCS_SYSTEM, GCS_COMPONENT, mav.MAV_MISSION_ACCEPTED, 0)
        t.join(timeout=5)
        assert got == [0, 1, 2] and out["code"] == mav.MAV_MISSION_ACCEPTED
    finally:
        t.join(timeout=10)
        vehicle.close()
        conn.close()
