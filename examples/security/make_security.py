"""Make one Zenoh user per robot, and the router's access control for a fleet.

Writes, into --out:

    credentials.txt       the router's user:password dictionary (zenoh usrpwd)
    router.json5          the coordinator's embedded router (or `coalition-fleet router`):
                          user/password authentication and access_control, default deny
    coordinator.json5     a coordinator as a client of that router (standby coordinators,
                          a coordinator behind a zenohd deployment)
    operator.json5        the operator console / `coalition-fleet operator`
    recorder.json5        `coalition-fleet record` (read-only)
    agent-<id>.json5      one per robot: FleetAgent(config=client_config(config_file=...))

Passwords already in --out/credentials.txt are kept, so adding a robot is running this
again with the longer list: only the new robot gets a new password.

    python examples/security/make_security.py --fleet-file agents/fleets/robotarium.toml \\
        --listen tcp/0.0.0.0:7447 --connect tcp/192.168.1.10:7447 --out /etc/coalition-fleet
    python examples/security/make_security.py --fleet robotarium --agents alpha beta \\
        --example --out examples/security        # the shipped example (public passwords)

Run it with a Python that has the robot SDK (`pip install ./agents`, or the project's
.venv): robots' keys are spelt by `coalition_agent.keys`, the one place they are.

--tls also makes a certificate authority and the router's certificate (openssl), switches
every endpoint to tls/ and gives the clients the authority to check the router with.
See README.md beside this file and docs/security.md.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import subprocess
import sys
from pathlib import Path

from coalition_agent.keys import Keys

NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")  # an agent id without ':' (the dictionary's separator)
ROLES = ("coordinator", "operator", "recorder")
MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
SHARED = ["agents: watch the coordinator", "agents: see the coordinator",
          "agents: see the coordinator listen"]
WARNING = ("// EXAMPLE ONLY: these passwords are public. Make your own with\n"
           "//   python examples/security/make_security.py --out DIR ...\n")


def rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages,
            "key_exprs": keys}


def access_control(fleet: str, agents: list[str]) -> dict:
    """Default deny; the coordinator may do anything in the fleet; observers (operator,
    recorder) may follow it; the operator may ask the coordinator and demonstrate; each
    agent may say only its own advertisement, ack, status, pose and liveliness, and hear only its
    own assignment and refusals (and whether a coordinator is alive)."""
    p = f"coalition/{fleet}"
    rules = [
        rule("coordinator: anything in the fleet", ["ingress", "egress"], MESSAGES, [f"{p}/**"]),
        rule("observe: subscribe", ["ingress"],
             ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
             [f"{p}/**"]),
        rule("observe: receive", ["egress"],
             ["put", "delete", "liveliness_token", "declare_subscriber"], [f"{p}/**"]),
        rule("operator: ask the coordinator", ["ingress"], ["query"], [f"{p}/coordinator/**"]),
        rule("operator: hear the answers", ["egress"], ["reply"], [f"{p}/coordinator/**"]),
        rule("operator: demonstrate", ["ingress"], ["put"], [f"{p}/operator/demonstration"]),
        # the recorder keeps the task book and answers a starting coordinator's query for it
        rule("recorder: keep the task book", ["ingress"], ["declare_queryable", "reply"],
             [f"{p}/book"]),
        rule("recorder: be asked for the task book", ["egress"], ["query"], [f"{p}/book"]),
        rule("agents: watch the coordinator", ["ingress"],
             ["declare_liveliness_subscriber", "liveliness_query"],
             [f"{p}/coordinator/alive"]),
        rule("agents: see the coordinator", ["egress"], ["liveliness_token"],
             [f"{p}/coordinator/alive"]),
        # a client's declared publisher sends only once the router told it of a matching
        # subscriber, and a subscriber is told only if its own key expression is allowed
        rule("agents: see the coordinator listen", ["egress"], ["declare_subscriber"],
             [Keys(fleet).agents(leaf) for leaf in ("advertisement", "ack", "status", "pose")]),
    ]
    subjects = [{"id": role, "usernames": [role]} for role in ROLES]
    policies = [
        {"subjects": ["coordinator"], "rules": ["coordinator: anything in the fleet"]},
        {"subjects": ["operator"],
         "rules": ["observe: subscribe", "observe: receive", "operator: ask the coordinator",
                   "operator: hear the answers", "operator: demonstrate"]},
        {"subjects": ["recorder"], "rules": ["observe: subscribe", "observe: receive",
                                             "recorder: keep the task book",
                                             "recorder: be asked for the task book"]},
    ]
    for a in agents:
        def k(leaf: str, a: str = a) -> str:
            return Keys(fleet).agent(a, leaf)
        own = [rule(f"agent {a}: say", ["ingress"], ["put"],
                    [k("advertisement"), k("ack"), k("status"), k("pose")]),
               rule(f"agent {a}: alive", ["ingress"], ["liveliness_token"], [k("alive")]),
               rule(f"agent {a}: subscribe", ["ingress"], ["declare_subscriber"],
                    [k("assignment"), k("refusal")]),
               rule(f"agent {a}: hear", ["egress"], ["put"], [k("assignment"), k("refusal")]),
               # its autopilot's link over the mesh (coalition_agent.tunnel): up from it,
               # down to it, its own keys only
               rule(f"agent {a}: autopilot link", ["ingress"], ["put", "declare_subscriber"],
                    [Keys(fleet).mavlink(a, "up"), Keys(fleet).mavlink(a, "down")]),
               rule(f"agent {a}: autopilot link down", ["egress"],
                    ["put", "declare_subscriber"],
                    [Keys(fleet).mavlink(a, "up"), Keys(fleet).mavlink(a, "down")])]
        rules += own
        subjects.append({"id": f"agent {a}", "usernames": [a]})
        policies.append({"subjects": [f"agent {a}"],
                         "rules": [r["id"] for r in own] + SHARED})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def dump(v, indent: str = "") -> str:
    """JSON, one line per object member; lists of strings kept on one line."""
    inner = indent + "  "
    if isinstance(v, dict) and v:
        items = [f"{inner}{json.dumps(k)}: {dump(x, inner)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(v, list) and any(isinstance(x, (dict, list)) for x in v):
        return "[\n" + ",\n".join(inner + dump(x, inner) for x in v) + "\n" + indent + "]"
    return json.dumps(v)


def flood_limits(fleet: str) -> dict:
    """Per client session (measured: one flooding session does not starve another): at most
    10 advertisements a second (state, repeated every 2 s, so a dropped one is healed), and
    no agent message or demonstration over the 64 KiB the coordinator accepts; both dropped
    at the router before anyone decodes them; poses at most 4 a second (the SDK sends 2; each
    replaces the last, so a dropped one is healed by the next). Acks and statuses are events,
    not state: a dropped one would be lost, so they are limited far above what a robot sends
    (100 a second each, one at least every 10 ms; the SDK spaces its own 50 ms apart,
    coalition_agent.EVENT_GAP_S), which still cuts a flood on them to 6.4 MB/s a robot; the
    coordinator rations the rest (coordinator/rations.py).  Downsampling keeps one message
    per interval per rule and session, not a bucket: a burst closer than that loses all but
    its first."""
    a = f"coalition/{fleet}/agent/*/*"  # every agent's keys: agent/<shard>/<id>/<leaf>

    def every(rid: str, leaf: str, freq: float) -> dict:
        return {"id": rid, "flows": ["ingress"], "messages": ["put"],
                "rules": [{"key_expr": f"{a}/{leaf}", "freq": freq}]}

    return {"downsampling": [every("advertisements", "advertisement", 10.0),
                             every("poses", "pose", 4.0),
                             every("acks", "ack", 100.0),
                             every("statuses", "status", 100.0)],
            "low_pass_filter": [{"id": "64 KiB", "flows": ["ingress"], "messages": ["put"],
                                 "key_exprs": [f"{a}/advertisement", f"{a}/ack", f"{a}/status",
                                               f"{a}/pose",
                                               f"coalition/{fleet}/operator/demonstration"],
                                 "size_limit": 65536}]}


def json5(header: str, doc: dict) -> str:
    return header + dump(doc) + "\n"


def client(user: str, password: str, connect: str, ca: str | None) -> dict:
    doc = {"mode": "client", "connect": {"endpoints": [connect]},
           "scouting": {"multicast": {"enabled": False}},
           "transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}
    if ca:
        doc["transport"]["link"] = {"tls": {"root_ca_certificate": ca}}
    return doc


def read_dictionary(path: Path) -> dict[str, str]:
    if not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            user, _, password = line.partition(":")
            out[user.strip()] = password.strip()
    return out


def make_tls(out: Path, host: str) -> tuple[Path, Path, Path]:
    """A certificate authority and the router's certificate for `host` (openssl)."""
    d = out / "tls"
    d.mkdir(parents=True, exist_ok=True)
    ca, ca_key = d / "ca.pem", d / "ca.key"
    cert, key, csr, ext = d / "router.pem", d / "router.key", d / "router.csr", d / "router.ext"
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    if not ca.exists():
        subprocess.run(["openssl", "req", "-x509", *ec, "-keyout", str(ca_key), "-out", str(ca),
                        "-days", "3650", "-subj", "/CN=coalition-fleet CA"],
                       check=True, capture_output=True)
    ip = re.fullmatch(r"[0-9.]+|\[?[0-9a-fA-F:]+\]?", host)
    san = f"IP:{host.strip('[]')}" if ip else f"DNS:{host}"
    ext.write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n")
    subprocess.run(["openssl", "req", *ec, "-keyout", str(key), "-out", str(csr),
                    "-subj", "/CN=coordinator"], check=True, capture_output=True)
    subprocess.run(["openssl", "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey",
                    str(ca_key), "-CAcreateserial", "-out", str(cert), "-days", "825",
                    "-extfile", str(ext)], check=True, capture_output=True)
    for p in (ca_key, key):
        p.chmod(0o600)
    return ca, cert, key


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fleet", help="fleet name (a key segment)")
    ap.add_argument("--fleet-file", metavar="FLEET.toml", help="fleet name and agent ids")
    ap.add_argument("--agents", nargs="*", default=[], metavar="ID", help="agent ids")
    ap.add_argument("--listen", default="tcp/127.0.0.1:7447", help="the router's endpoint")
    ap.add_argument("--connect", help="what clients connect to (default: --listen)")
    ap.add_argument("--dictionary", help="router.json5's dictionary_file (default: the "
                    "absolute path of OUT/credentials.txt)")
    ap.add_argument("--tls", action="store_true", help="TLS links, a CA and a router cert")
    ap.add_argument("--example", action="store_true",
                    help="fixed public passwords and relative paths: the shipped example")
    ap.add_argument("--out", required=True, metavar="DIR")
    args = ap.parse_args(argv)

    fleet, agents = args.fleet, list(args.agents)
    if args.fleet_file:
        sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
        from coalition_fleet.fleets import read_fleet
        spec = read_fleet(args.fleet_file)
        fleet = fleet or spec.fleet
        agents += [aid for aid, _ in spec.agents()]
    if not fleet or not NAME.match(fleet):
        ap.error("a fleet name (--fleet or --fleet-file) of A-Z a-z 0-9 _ . - is needed")
    for a in agents:
        if not NAME.match(a) or a in ROLES:
            ap.error(f"agent id {a!r}: 1-64 of A-Z a-z 0-9 _ . - and not one of {ROLES}")
    if len(set(agents)) != len(agents):
        ap.error("agent ids repeat")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dictionary = out / "credentials.txt"
    known = {} if args.example else read_dictionary(dictionary)
    users = [*ROLES, *agents]
    passwords = {u: f"{u}-example-password" if args.example else
                 known.get(u) or secrets.token_urlsafe(24) for u in users}
    listen, connect = args.listen, args.connect or args.listen
    ca = cert = key = None
    if args.tls:
        listen, connect = (re.sub(r"^tcp/", "tls/", e) for e in (listen, connect))
        host = connect.split("/", 1)[1].rsplit(":", 1)[0]
        ca, cert, key = make_tls(out, host)
    if args.example:
        where = "examples/security/"  # relative to the working directory: the repository
        dict_path = args.dictionary or where + "credentials.txt"
        ca, cert, key = ((where + "tls/" + p.name) if p else None for p in (ca, cert, key))
    else:
        dict_path = args.dictionary or str(dictionary.resolve())
        ca, cert, key = (str(p.resolve()) if p else None for p in (ca, cert, key))

    header = WARNING if args.example else ""
    router = {"mode": "router", "listen": {"endpoints": [listen]},
              "scouting": {"multicast": {"enabled": False}},
              "transport": {"auth": {"usrpwd": {
                  "user": "coordinator", "password": passwords["coordinator"],
                  "dictionary_file": dict_path}}},
              "access_control": access_control(fleet, agents), **flood_limits(fleet)}
    if args.tls:
        router["transport"]["link"] = {"protocols": ["tls"], "tls": {
            "listen_certificate": cert, "listen_private_key": key}}
    files = {
        "router.json5": json5(
            header + f"// Fleet {fleet!r}: the coordinator's router. Clients must log in "
            "(usrpwd);\n// the access control denies whatever a user's rules do not allow.\n",
            router),
        "coordinator.json5": json5(header + "// A coordinator as a client of router.json5.\n",
                                   client("coordinator", passwords["coordinator"], connect, ca)),
        "operator.json5": json5(header + "// The operator console and CLI.\n",
                                client("operator", passwords["operator"], connect, ca)),
        "recorder.json5": json5(header + "// The recorder (read-only).\n",
                                client("recorder", passwords["recorder"], connect, ca)),
    }
    for a in agents:
        files[f"agent-{a}.json5"] = json5(header + f"// Robot {a!r}.\n",
                                          client(a, passwords[a], connect, ca))
    files["credentials.txt"] = "".join(f"{u}:{passwords[u]}\n" for u in users)
    for name, text in files.items():
        path = out / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        path.chmod(0o644 if args.example else 0o600)
    print(f"wrote {len(files)} files for fleet {fleet!r} ({len(agents)} agents) to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
