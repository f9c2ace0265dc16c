"""The task reader's evaluation splits that only the tests read (``tests/data/reader``, not in
the wheel: test15, test16 and test17 with their pairs); any other name is a shipped set."""

from __future__ import annotations

import json
from pathlib import Path

from avmc.llm.corpus import load

SPLITS = Path(__file__).resolve().parent / "data" / "reader"


def load_split(name: str) -> list[dict]:
    """An evaluation split beside the tests, else the shipped set of that name."""
    path = SPLITS / f"{name}.jsonl"
    if not path.exists():
        return load(name)
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip()]
