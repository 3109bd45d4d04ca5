"""The robot side of coalition-fleet: embed `FleetAgent` in a robot's software.

Depends only on eclipse-zenoh and msgpack.  An agent declares its presence (a Zenoh
liveliness token), advertises its id, species and named traits, updates them at run time,
receives, acknowledges and releases assignments, reports task status and progress and where
it is (`report_pose`, at most twice a second), and hears why its advertisement was refused if
it was.  The reference is docs/sdk.md.

    with FleetAgent("robotarium", "my-robot-1", "ground", {"payload_lb": 10.0, "ground": 1.0},
                    on_assignment=print) as robot:
        ...
        robot.update_traits(payload_lb=4.0)  # a weakened battery
        robot.report("completed")

The package is split by concern and re-exported here: `agent` (`FleetAgent`), `config`
(Zenoh configurations), `assignments` (what a robot may obey), `keys`, `messages` (the
message types and their records), `inbox`, `version` (the bus protocol's).
"""

from __future__ import annotations

from .agent import (
    EVENT_GAP_S,
    MAX_ASSIGNMENT_BYTES,
    MAX_INBOX,
    MAX_REFUSAL_BYTES,
    NO_COORDINATOR_S,
    POSE_PERIOD_S,
    STATES,
    FleetAgent,
)
from .assignments import MAX_EPOCH_AHEAD_NS, assignment_problem
from .config import MAX_CONFIG_BYTES, MAX_CONFIG_DEPTH, client_config, load_config, zenoh_reason
from .inbox import Inbox
from .keys import DEFAULT_FLEET, Keys
from .messages import (
    Ack,
    Advertisement,
    Assignment,
    Coalition,
    Demonstration,
    Explanation,
    Mission,
    Plan,
    Pose,
    Presence,
    Record,
    Refusal,
    TaskSet,
    TaskStatus,
)
from .version import PROTOCOL

__all__ = ["FleetAgent", "DEFAULT_FLEET", "PROTOCOL", "Keys", "client_config", "load_config",
           "zenoh_reason", "assignment_problem", "Inbox", "Record",
           "Advertisement", "Assignment", "Ack", "TaskStatus", "Refusal", "Pose", "Mission",
           "Presence", "Coalition", "Plan", "Explanation", "TaskSet", "Demonstration",
           "STATES", "MAX_INBOX", "MAX_REFUSAL_BYTES", "MAX_ASSIGNMENT_BYTES", "POSE_PERIOD_S",
           "EVENT_GAP_S", "NO_COORDINATOR_S", "MAX_CONFIG_BYTES", "MAX_CONFIG_DEPTH",
           "MAX_EPOCH_AHEAD_NS"]
