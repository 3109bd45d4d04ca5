"""FLEET.toml and TASKS.toml: read, and refused with one clear line."""

from __future__ import annotations

import pytest

from coalition_fleet.cli import main
from coalition_fleet.fleets import read_fleet, read_tasks


def test_shipped_fleets_and_tasks_read(tmp_path):
    root = __import__("pathlib").Path(__file__).resolve().parents[1] / "agents" / "fleets"
    rob = read_fleet(root / "robotarium.toml")
    assert [s.count for s in rob.species] == [5, 4, 3, 1]
    assert read_fleet(root / "starcraft.toml").fleet == "starcraft"
    assert [t.name for t in read_tasks(root / "robotarium-tasks.toml")] == [
        "move_debris", "search_urban", "retrieve_narrow"]


AIR = '[[species]]\nname = "air"\ncount = 2\ntraits = {p = 1}\n'


@pytest.mark.parametrize("text, message", [
    ("not = [toml", "not TOML"),
    ('fleet = "x"\n', "needs at least one [[species]]"),
    ('[[species]]\nname = "a"\ncount = -1\ntraits = {p = 1}\n', "whole number"),
    ('[[species]]\nname = "a"\ncount = 1\ntraits = {p = -1}\n', "≥ 0"),
    ('[[species]]\nname = "a b"\ncount = 1\ntraits = {p = 1}\n', "must be 1"),
    ('[[species]]\nname = "a"\ncount = 1\ntraits = {p = 1}\n'
     '[[species]]\nname = "a"\ncount = 1\ntraits = {p = 1}\n', "duplicate"),
    ('[[species]]\nname = "a"\ncount = 9223372036854775807\ntraits = {p = 1}\n',
     "from 0 to 10000"),  # agents would fork without end
    ('[[species]]\nname = "a"\ncount = 6000\ntraits = {p = 1}\n'
     '[[species]]\nname = "b"\ncount = 6000\ntraits = {p = 1}\n', "10000 robots in all"),
    ("".join(f'[[species]]\nname = "s{i}"\ncount = 0\ntraits = {{p = 1}}\n' for i in range(65)),
     "65 [[species]] tables, at most 64"),  # the allocator's limit
    ("# " + "x" * (1024 * 1024) + "\n", "bytes, at most 1048576"),  # refused unparsed
    (AIR + 'autopilots = [{endpoint = "udpout:h:1", system = 1}]\n', "a list of 2 tables"),
    (AIR + 'mavlink = true\nautopilots = []\n', "exclude each other"),
    (AIR + 'autopilots = [{endpoint = "udpout:h:1", system = 255}, '
     '{endpoint = "udpout:h:2", system = 1}]\n', "system must be a whole number from 1 to 254"),
    (AIR + 'autopilots = [{endpoint = "udpout:h:1", system = 1}, '
     '{endpoint = "udpout:h:1", system = 1}]\n', "already another robot's"),
    (AIR + 'autopilots = [{endpoint = "udpout:h:1", system = 1, port = 3}, '
     '{endpoint = "udpout:h:2", system = 1}]\n', "only endpoint, system and component"),
    (AIR + 'mavlink = "yes"\n', "mavlink must be true or false"),
])
def test_bad_fleet_files_are_refused(tmp_path, capsys, text, message):
    f = tmp_path / "fleet.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        read_fleet(f)
    assert main(["agents", str(f), "--seconds", "0"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bad_tasks_file_is_refused_by_the_coordinator_command(tmp_path, capsys):
    f = tmp_path / "tasks.toml"
    f.write_text('[[task]]\nname = "a"\nlocation = {lat = "north", lon = 0}\n')
    assert main(["coordinator", "--tasks", str(f), "--strategies", "nope.json"]) == 2
    assert "finite number" in capsys.readouterr().err


@pytest.mark.parametrize("location, message", [
    ("{lat = 999, lon = 0}", "lat must be within [-90, 90]"),
    ("{lat = 1, lon = 1e20}", "lon must be within [-180, 180]"),
    ("{lat = 1, lon = 2, alt = 20000}", "alt must be within [0, 10000]"),
    ("{lat = 1}", "needs both lat and lon"),
    ("{lat = 1, lon = 2, x = 3}", "only lat, lon and alt"),
])
def test_task_locations_outside_what_can_be_flown_are_refused(tmp_path, location, message):
    f = tmp_path / "tasks.toml"
    f.write_text(f'[[task]]\nname = "t"\nlocation = {location}\n')
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        read_tasks(f)


def test_an_endpoint_no_mavlink_link_can_open_is_refused_before_any_robot_starts(tmp_path,
                                                                                  capsys):
    f = tmp_path / "fleet.toml"
    f.write_text(AIR + 'autopilots = [{endpoint = "udpout:h:1", system = 1}, '
                 '{endpoint = "serial:/dev/ttyUSB0", system = 2}]\n')
    assert main(["agents", str(f), "--seconds", "0"]) == 2
    err = capsys.readouterr().err
    assert "species 'air', autopilots[1]: MAVLink endpoint 'serial:/dev/ttyUSB0'" in err
    assert len(err.strip().splitlines()) == 1
