"""An operator's demonstration of the live team: checked, then a `demonstration/1` message.

The operator says, per task, how many robots of each live species join it; the message
carries the team as the coordinator reports it, so the recorder's log holds a complete
demonstration (X and Q) to learn from.  Pure: the CLI and the console publish it.
"""

from __future__ import annotations

from coalition_fleet.allocation.documents import parse_demonstrations


def demonstration_message(status: dict, assignment: dict, operator: str | None = None,
                          source: str = "operator") -> dict:
    """The message for `assignment` ({task: {species: count}}) on the team of `status` (the
    coordinator's status reply); ValueError (one line) if it does not fit the team."""
    if not isinstance(assignment, dict) or not any(assignment.values()):
        raise ValueError("no robots assigned: nothing to demonstrate")
    assignment = {t: {s: n for s, n in c.items() if n} for t, c in assignment.items()
                  if isinstance(c, dict) and any(c.values())}
    msg = {"schema": "demonstration/1", "traits": status["traits"], "tasks": status["tasks"],
           "species": [{"name": s, "count": n, "traits": status["team_traits"][s]}
                       for s, n in status["team"].items()],
           "assignment": assignment, "source": source}
    if operator:
        msg["operator"] = operator
    parse_demonstrations({"traits": msg["traits"], "tasks": msg["tasks"],  # checks the counts
                          "demonstrations": [{"species": msg["species"],
                                              "assignment": assignment}]})
    return msg
