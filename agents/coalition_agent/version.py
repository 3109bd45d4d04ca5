"""The bus protocol's version, and how a peer of an older one is recognised.

A robot written from an older docs/protocol.md used to be ignored in silence: the keys had
moved (`agent/<id>/…` became `agent/<shard>/<id>/…` on 2026-12-19) and nothing answered on
the old ones.  The version is now said where a peer looks first (every advertisement's
`protocol`, the coordinator's status), and a coordinator answers a robot of an older layout
or version with a `refusal/1` on the refusal key of the robot's own layout, which names the
version the fleet speaks and where the documentation is (docs/protocol.md, "Versions").

Versions (the compatibility rule is docs/protocol.md's "Versions"):

1. 2026-12-14: `coalition/<fleet>/agent/<id>/<leaf>`.
2. 2026-12-19: a shard above the id, `agent/<shard>/<id>/<leaf>`.
3. 2026-12-25: advertisements carry `protocol` (an older coordinator's closed
   advertisement schema refuses it: upgrade coordinators before their robots).
"""

from __future__ import annotations

PROTOCOL = 3  # the version this SDK and this coalition-fleet speak
UNDERSTOOD = frozenset({2, 3})  # admitted: the current version and the one before it
OLDEST = 1  # the oldest version a coordinator recognises (and answers, if not understood)
DOCS = "docs/protocol.md of coalition-fleet, sections Versions and Changes"
INTRODUCED = {1: "2026-12-14", 2: "2026-12-19", 3: "2026-12-25"}
LAYOUT = {1: "coalition/<fleet>/agent/<id>/<leaf>",
          2: "coalition/<fleet>/agent/<shard>/<id>/<leaf>",
          3: "coalition/<fleet>/agent/<shard>/<id>/<leaf>"}
UNDERSTOOD_UNTIL = {2: "2027-01-22"}  # an older version still admitted, until this date


def advertised_version(msg) -> int:
    """The version an advertisement on today's layout speaks: its `protocol`, or 2 (an
    advertisement of version 2 carried none)."""
    v = msg.get("protocol") if hasattr(msg, "get") else None
    return v if type(v) is int and v >= 1 else 2


def notice(version: int, key_shard: str | None = None, shard: str | None = None) -> str:
    """The one line told to a peer of `version` (or of a wrong shard): what the fleet
    speaks, what the peer said, and where to read more."""
    if key_shard is not None:
        said = (f"this key's shard {key_shard} is not its id's ({shard}: "
                "crc32(id) mod 64 as two hex digits)")
    elif version in UNDERSTOOD:
        said = (f"this robot speaks version {version}, still understood until "
                f"{UNDERSTOOD_UNTIL.get(version, 'further notice')}: upgrade coalition-agent")
    else:
        said = (f"this robot speaks version {version} ({LAYOUT.get(version, 'unknown keys')}), "
                "which it no longer understands: nothing it sends is planned with")
    return (f"bus protocol: this fleet speaks version {PROTOCOL} (keys {LAYOUT[PROTOCOL]}); "
            f"{said}; see {DOCS}")
