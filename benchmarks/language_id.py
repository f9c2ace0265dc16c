"""Telling a task text in another language from English, route by route: the script alone,
fastText's identifier alone, the reader's vocabulary alone, and the three together as
``llm/language.py`` combines them; on 103 texts in 54 languages (tests/data/languages.jsonl)
and 5 900 English texts (the reader's corpora and splits, and English quoting foreign names).

    python benchmarks/language_id.py

Prints the table of docs/advisor.md: per language group the foreign texts taken for English
(false English), the English texts taken for foreign (false foreign), and the cost a text.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avmc.llm import language as L  # noqa: E402
from avmc.llm.corpus import (  # noqa: E402
    HANDWRITTEN,
    TEST,
    pair_texts,
    training_corpus,
    written_clauses,
)
from tests.reader_splits import load_split  # noqa: E402
from tests.test_task_text import NAMES_AND_LOANS  # noqa: E402

SCRIPTS = {"ru", "uk", "bg", "sr", "el", "ar", "fa", "he", "hi", "bn", "ta", "th", "zh", "ja",
           "ko", "ka", "hy", "am"}
NAMED = {"de", "fr", "es", "it", "pt", "nl"}


def english_texts() -> list[str]:
    texts = [t["text"] for t in training_corpus()] + [c["text"] for c in written_clauses()]
    for name, pairs in [*HANDWRITTEN, TEST, *((f"test{k}", f"test{k}_pairs")
                                              for k in (15, 16, 17))]:
        texts += [t["text"] for t in load_split(name) + pair_texts(load_split(pairs))]
    return texts + NAMES_AND_LOANS


def routes(text: str) -> dict[str, bool]:
    letters = [c for c in text if c.isalpha()]
    script = bool(letters) and L._foreign_script(letters) is not None
    s = L.language_signals(text)
    return {"script (Unicode names)": script,
            "identifier (fastText lid.176: English < 0.1)": s["english"] < L.ENGLISH_AT_MOST,
            "vocabulary (under 0.4 of the words whole)": s["words"] >= L.MIN_WORDS
            and s["covered"] < L.FEW_COVERED,
            "all three (llm/language.py)": L.foreign_language(text) is not None}


def group(code: str) -> str:
    if code in SCRIPTS:
        return "other scripts"
    return "Latin: German ... Dutch" if code in NAMED else "Latin: the others"


def main() -> None:
    rows = [json.loads(line) for line in (ROOT / "tests" / "data" / "languages.jsonl")
            .read_text(encoding="utf-8").splitlines()]
    english = english_texts()
    start = time.perf_counter()
    foreign = [(group(r["lang"]), routes(r["text"])) for r in rows]
    flagged = [routes(t) for t in english]
    per_text_ms = (time.perf_counter() - start) / (len(rows) + len(english)) * 1e3
    groups = sorted({g for g, _ in foreign})
    print("| route | " + " | ".join(f"{g} ({sum(x == g for x, _ in foreign)}): false English"
                                     for g in groups)
          + f" | English ({len(english)}): false foreign |")
    print("|---|" + "---|" * (len(groups) + 1))
    for route in flagged[0]:
        cells = [sum(not r[route] for g2, r in foreign if g2 == g) for g in groups]
        wrong = sum(r[route] for r in flagged)
        print(f"| {route} | " + " | ".join(str(c) for c in cells) + f" | {wrong} |")
    print(f"cost: {per_text_ms:.2f} ms a text for every route together")


if __name__ == "__main__":
    main()
