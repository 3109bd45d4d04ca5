"""Tables in the docs are written by the command that measures them, never by hand.

A reference (docs/solver.md, docs/results.md, …) marks each measured table:

    <!-- table NAME: written by COMMAND; do not edit by hand -->
    | … |
    <!-- end table NAME -->

and a benchmark's `--doc FILE` (benchmarks/solver.py) or this script puts the table between
the marks, from the Markdown the benchmark wrote (`--markdown FILE`, kept in
benchmarks/history/ with its commit, machine and load):

    python benchmarks/doc_tables.py DOC NAME FROM.md "TITLE" [--nth N] [--source "COMMAND"]

takes the (Nth) table headed `**TITLE**` or `## TITLE` in FROM.md (the form every
`--markdown` output and every experiment's `summary.md` and `seeds.md` has); TITLE `*` counts
every table of the file.
A name whose marks are missing is an error (exit 2), so a renamed table cannot be left
stale in silence.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

BEGIN = "<!-- table {name}: written by {source}; do not edit by hand -->"
END = "<!-- end table {name} -->"


def run_header(script: str, argv: list[str]) -> str:
    """The line a benchmark's `--markdown` file starts with: the command, the commit, when,
    and the machine (its cores and load average at the end), so that a table kept in
    benchmarks/history/ says what it was measured on."""
    import os
    import subprocess
    import time

    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True, cwd=Path(__file__).resolve().parent).stdout.strip()
    load = Path("/proc/loadavg").read_text().split()[:3]
    return (f"`benchmarks/{script} {' '.join(argv)}` at {head}, "
            f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores, "
            f"load average at the end {' / '.join(load)}\n\n")


def tables(markdown: str) -> dict[str, list[str]]:
    """The tables of a benchmark's or an experiment's Markdown output, by their `**title**`
    or `## heading` just above, in order (a file of several runs has several of one
    title)."""
    out: dict[str, list[str]] = {}
    for bold, heading, body in re.findall(r"^(?:\*\*(.+?)\*\*|#+ (.+?))\n\n((?:\|.*\n?)+)",
                                          markdown, flags=re.M):
        out.setdefault(bold or heading, []).append(body.rstrip("\n"))
    return out


def all_tables(markdown: str) -> list[str]:
    """Every table of a Markdown file, titled or not, in order."""
    return [m.group(0).rstrip("\n") for m in re.finditer(r"(?:^\|.*\n?)+", markdown, re.M)]


def embed(doc: Path, name: str, table: str, source: str) -> None:
    """Put `table` between `doc`'s marks for `name` (ValueError if it has none).  `source`
    names the command, and the run it came from (`run: benchmarks/history/…`), which
    tests/test_contract.py holds the table to."""
    text = doc.read_text()
    begin = re.compile(r"^<!-- table " + re.escape(name) + r": written by .*?-->$", re.M)
    m = begin.search(text)
    end = END.format(name=name)
    stop = text.find(end, m.end()) if m else -1
    if m is None or stop < 0:
        raise ValueError(f"{doc} has no marks for table {name!r}")
    head = BEGIN.format(name=name, source=source)
    doc.write_text(text[:m.start()] + head + "\n" + table.rstrip("\n") + "\n" + text[stop:])


def marked(doc: Path) -> dict[str, tuple[str, str]]:
    """The marked tables of a doc: name → (the command that wrote it, the table)."""
    text = doc.read_text()
    out = {}
    for m in re.finditer(r"^<!-- table (.+?): written by (.+?); do not edit by hand -->\n"
                         r"(.*?)^<!-- end table \1 -->", text, flags=re.M | re.S):
        out[m.group(1)] = (m.group(2), m.group(3).rstrip("\n"))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("doc", type=Path)
    ap.add_argument("name")
    ap.add_argument("source_file", type=Path, metavar="FROM.md")
    ap.add_argument("title")
    ap.add_argument("--source", default=None, help="the command that wrote FROM.md")
    ap.add_argument("--nth", type=int, default=1, help="the Nth table of that title (1)")
    args = ap.parse_args(argv)
    try:
        text = args.source_file.read_text()
        found = tables(text)
        if args.title == "*":  # any table, by its place in the file
            found["*"] = all_tables(text)
        if len(found.get(args.title, [])) < args.nth:
            raise ValueError(f"{args.source_file} has no table **{args.title}** (it has: "
                             f"{', '.join(found) or 'none'})")
        embed(args.doc, args.name, found[args.title][args.nth - 1],
              args.source or f"the command recorded in {args.source_file}")
    except (OSError, ValueError) as exc:
        print(f"doc_tables: {exc}", file=sys.stderr)
        return 2
    print(f"{args.doc}: table {args.name} written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
