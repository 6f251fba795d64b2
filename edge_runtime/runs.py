"""The run folders of a device service (RECORD/RUN, PREDICTIONS/RUN): each start takes the next number of a
sequence kept in the folders themselves, never the wall clock, so a board without a real-time clock that boots
"before" its last run still names its next run after it.

A run is `run-NNNNNN` (six digits, zero-padded, so name order is start order: `run-000010` after `run-000002`,
which is how `folder:RECORD` reads a folder of runs). Each parent folder keeps the last number it handed out in
SEQUENCE_FILE (written atomically); the next run is one past the highest of every parent's file and every
numbered run folder already there, so a lost or stale file never reuses a number.
"""
from __future__ import annotations

import re
from pathlib import Path

from proxytta_edge.adapters.atomic import atomic_write_text
from proxytta_edge.adapters.errors import KitError

RUN_PREFIX = "run-"
DIGITS = 6
SEQUENCE_FILE = "run-sequence"  # the last run number handed out in this folder, as text
_NUMBERED = re.compile(rf"^{RUN_PREFIX}(\d{{{DIGITS},}})$")


def run_name(number: int) -> str:
    return f"{RUN_PREFIX}{number:0{DIGITS}d}"


def last_run_number(folder: Path) -> int:
    """The highest number this folder has handed out or holds (0: none)."""
    numbers = [0]
    seq = folder / SEQUENCE_FILE
    if seq.is_file():
        text = seq.read_text().strip()
        if not text.isdigit():
            raise KitError(f"{seq}: expected the last run number (digits), got {text[:40]!r}")
        numbers.append(int(text))
    if folder.is_dir():
        numbers += [int(m.group(1)) for p in folder.iterdir() if p.is_dir() and (m := _NUMBERED.match(p.name))]
    return max(numbers)


def next_run_id(*parents: str | Path | None) -> str:
    """The next run id of every given parent folder (None ones are skipped), recorded in each before it is used."""
    folders = [Path(p).expanduser() for p in parents if p]
    number = max((last_run_number(f) for f in folders), default=0) + 1
    for f in folders:
        atomic_write_text(f / SEQUENCE_FILE, f"{number}\n")
    return run_name(number)
