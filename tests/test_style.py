"""The code base stays ruff-clean (configuration in pyproject.toml)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", str(ROOT)], capture_output=True,
                         text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr


def test_protocol_md_names_every_message_type_as_the_code_does():
    """docs/protocol.md's "Message types" table is the contract a third party reads: every
    tag the code knows, its schema file (which exists) and its MCAP schema name, once."""
    import re

    from coalition_agent.keys import AGENT_LEAVES, FLEET_LEAVES
    from coalition_agent.messages import REGISTRY

    from coalition_fleet.protocol import MESSAGES

    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split("## Message types", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `([a-z_]+/\d+)` \| `([a-z-]+)\.schema\.json` \| `([a-z-]+)` \| "
                      r"`([^`]+)` \| ([^|]+) \|", section, flags=re.M)
    table = {tag: (schema, mcap, key) for tag, schema, mcap, key, _ in rows}
    for tag, *_, sender in rows:  # the "from" column is the registry's sender
        said = REGISTRY[tag].sender
        assert sender.strip() == said or (said == "liveliness" and "liveliness" in sender), tag
    assert len(rows) == len(table) == len(MESSAGES), sorted(table)
    for tag, kind in MESSAGES.items():
        schema, mcap, key = table[tag]
        assert schema == mcap == kind, tag
        assert (ROOT / "schemas" / f"{kind}.schema.json").is_file(), kind
        leaf = key.rsplit("/", 1)[-1]
        assert AGENT_LEAVES.get(leaf) == tag or FLEET_LEAVES.get(leaf) == tag or \
            tag in ("coalition/1", "demonstration/1", "task_state/1"), (tag, key)


def test_the_tests_helpers_have_one_import_root():
    """`support.fleet` and `tests.support.fleet` would be two modules, each with its own
    free-port counter: tests import the helpers one way only (pyproject's pythonpath)."""
    import re

    twice = [p.name for p in sorted((ROOT / "tests").rglob("*.py"))
             if re.search(r"^\s*(from|import) tests\.support", p.read_text(), re.M)]
    assert twice == []
