"""Fault counts of the reliability tests (docs/reliability.md, section 9).

A test that injects faults calls ``count(fault, injected, survived, lost)``; with
``GAPL_FAULT_REPORT=<file>`` set, ``tests/conftest.py`` adds the session's totals to that JSON file
(class -> [injected, survived, data lost]) when the session ends, so several runs accumulate.
"""

from __future__ import annotations

import collections
import json
from pathlib import Path

FAULTS: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0, 0])


def count(fault: str, injected: int, survived: int, lost: int = 0) -> None:
    row = FAULTS[fault]
    row[0] += injected
    row[1] += survived
    row[2] += lost


def write_report(path: str | Path) -> None:
    path = Path(path)
    old = json.loads(path.read_text()) if path.exists() else {}
    for k, v in FAULTS.items():
        old[k] = [a + b for a, b in zip(old.get(k, [0, 0, 0]), v)]
    path.write_text(json.dumps(old, indent=1, sort_keys=True))
