"""A robot's Zenoh configuration: a client of the fleet's router(s), or a file, checked
before zenoh reads it (docs/sdk.md)."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence

import zenoh

MAX_CONFIG_BYTES = 1024 * 1024  # a zenoh configuration file
MAX_CONFIG_DEPTH = 64  # nesting of its maps and lists


def load_config(path: str) -> zenoh.Config:
    """A zenoh configuration file (JSON5, JSON or YAML), checked before zenoh parses it:
    zenoh's parser crashes the process (a stack overflow, SIGSEGV) on a file nested some
    thousands deep, so a file over MAX_CONFIG_BYTES or nested deeper than MAX_CONFIG_DEPTH
    is refused.  Any problem is a ValueError of one line naming the file."""
    what = f"zenoh configuration {path}"
    try:
        size = os.stat(path).st_size
        if size > MAX_CONFIG_BYTES:
            raise ValueError(f"{what}: {size} bytes, at most {MAX_CONFIG_BYTES}")
        with open(path, "rb") as f:
            text = f.read(MAX_CONFIG_BYTES + 1).decode("utf-8")
    except OSError as exc:
        raise ValueError(f"{what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what}: not UTF-8 text") from None
    depth = _nesting(text)
    if depth > MAX_CONFIG_DEPTH:
        raise ValueError(f"{what}: nested {depth} deep, at most {MAX_CONFIG_DEPTH}")
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ValueError(f"{what}: {zenoh_reason(exc)[:300]}") from None


def zenoh_reason(exc: BaseException) -> str:
    """A zenoh error's message on one line, without the paths of zenoh's Rust source that
    its messages carry ("... at /root/.cargo/.../tcp.rs:61."), which say nothing to a user."""
    why = " ".join(str(exc).split())
    return re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", why).strip()


def _nesting(text: str) -> int:
    """The deepest nesting of [ and { in JSON5 text, outside strings and comments (a bound
    for YAML's flow style too; block style is bounded by the file's size)."""
    depth = deepest = 0
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":  # a string: skip to its closing quote
            i += 1
            while i < n and text[i] != c:
                i += 2 if text[i] == "\\" else 1
        elif text.startswith("//", i) or c == "#":
            i = text.find("\n", i)
            i = n if i < 0 else i
        elif text.startswith("/*", i):
            i = text.find("*/", i + 2)
            i = n if i < 0 else i + 1
        elif c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
        i += 1
    return deepest


def client_config(connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
                  config_file: str | None = None) -> zenoh.Config:
    """A Zenoh client session towards the fleet's router(s), multicast scouting off; or the
    configuration in `config_file` as it is (`load_config`)."""
    config = load_config(config_file) if config_file else zenoh.Config()
    if not config_file:
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
        config.insert_json5("scouting/multicast/enabled", "false")
    return config
