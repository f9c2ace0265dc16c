"""How the offline reader and the local model (``--llm local``, Gemma 3 270M) read task texts:
in 54 other languages (tests/data/languages.jsonl) and on an English split, each text right,
unsure (the offline reader's equal priorities, or the model's "balanced") or wrong.

    python benchmarks/local_reader.py [--english test17] [--limit N]

Needs the ``local`` extra; prints one table (the numbers in docs/advisor.md) and the seconds
per text. A reading is "right" where the priority named (the largest) is the text's label.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avmc.envs.config import EnvConfig  # noqa: E402
from avmc.llm.advisors import LocalAdvisor, OfflineAdvisor  # noqa: E402
from avmc.llm.shaping import gain_limits  # noqa: E402
from tests.reader_splits import load_split  # noqa: E402

LABEL = {"safety": "safety", "compliance": "compliance", "efficiency": "efficiency"}
SCRIPTS = {"ru", "uk", "bg", "sr", "el", "ar", "fa", "he", "hi", "bn", "ta", "th", "zh", "ja",
           "ko", "ka", "hy", "am"}
NAMED = {"de", "fr", "es", "it", "pt", "nl"}  # the six the last round's word list knew


def verdict(priorities: dict | None, label: str) -> str:
    if not priorities or len(set(round(v, 6) for v in priorities.values())) == 1:
        return "unsure"
    return "right" if max(priorities, key=priorities.get) == LABEL[label] else "wrong"


def group(code: str) -> str:
    if code == "en":
        return "English"
    if code in SCRIPTS:
        return "other scripts"
    return "Latin: the six named" if code in NAMED else "Latin: the others"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--english", default="test17")
    parser.add_argument("--limit", type=int, default=None)
    args = parser.parse_args()
    rows = [json.loads(line) for line in (ROOT / "tests" / "data" / "languages.jsonl")
            .read_text(encoding="utf-8").splitlines()]
    rows += [{"lang": "en", **r} for r in load_split(args.english)]
    rows = rows[: args.limit] if args.limit else rows
    limits = gain_limits(EnvConfig(configuration="E").gain_box())
    offline, local = OfflineAdvisor(limits), LocalAdvisor(limits, log=lambda _: None)
    table: dict[str, dict[str, dict[str, int]]] = {}
    spent = 0.0
    for row in rows:
        for name, advisor in (("offline", offline), ("local", local)):
            start = time.perf_counter()
            call = advisor.advise(row["text"], None, 1)
            if name == "local":
                spent += time.perf_counter() - start
            guidance = call.parsed()
            said = "failed" if call.fallback and name == "local" else verdict(
                guidance.priorities, row["label"])
            cell = table.setdefault(group(row["lang"]), {}).setdefault(name, {})
            cell[said] = cell.get(said, 0) + 1
    print("| texts | n | offline right / unsure / wrong | local right / unsure / wrong / "
          "failed |")
    print("|---|---|---|---|")
    for name, cells in table.items():
        o, m = cells["offline"], cells["local"]
        n = sum(o.values())
        print(f"| {name} | {n} | {o.get('right', 0)} / {o.get('unsure', 0)} / "
              f"{o.get('wrong', 0)} | {m.get('right', 0)} / {m.get('unsure', 0)} / "
              f"{m.get('wrong', 0)} / {m.get('failed', 0)} |")
    print(f"local model: {spent / len(rows):.2f} s a text (its server's start included)")
    if local.server is not None:
        local.server.stop()


if __name__ == "__main__":
    main()
