"""Numbers with units in a task description, read into the predicate thresholds.

"at most 10 N" sets F* (``force_n``), "within half a second" t* (``time_s``), "no stiffer than
300 N/m" K* (``stiffness_n_per_m``), "slower than 0.2 m/s at the goal" v* (``speed_m_s``):
the thresholds of ``llm/guidance.Thresholds``, in SI units. A number is a digit string
("0.4", ".5", "1,5", "1e3" is not one) or a number word ("half a", "two"); units are matched
as whole words, so "5 Nm" (a torque) and "3 min" are not read. Where a quantity is stated more
than once the strictest value is kept (the smallest; bounds are checked later, in
``guidance.clamp_guidance``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["StatedThreshold", "stated_thresholds", "strictest", "threshold_scores"]

WORDS = {"a quarter of a": 0.25, "a quarter": 0.25, "quarter of a": 0.25, "half a": 0.5,
         "a half": 0.5, "a tenth of a": 0.1, "a": 1.0, "an": 1.0, "one": 1.0, "two": 2.0,
         "three": 3.0, "four": 4.0, "five": 5.0, "six": 6.0, "seven": 7.0, "eight": 8.0,
         "nine": 9.0, "ten": 10.0, "fifteen": 15.0, "twenty": 20.0, "thirty": 30.0,
         "fifty": 50.0, "hundred": 100.0, "a hundred": 100.0, "one hundred": 100.0}
# "two-tenths of a second" (written after test15 was read: it had set nothing)
WORDS |= {f"{word}{dash}tenth{'s' if n > 1 else ''} of a": n / 10
          for n, word in enumerate(("one", "two", "three", "four", "five", "six", "seven",
                                    "eight", "nine"), start=1) for dash in ("-", " ")}
_WORD = "|".join(sorted((re.escape(w) for w in WORDS), key=len, reverse=True))
_NUMBER = rf"(?P<number>\d{{1,3}}(?:,\d{{3}})+(?!\d)|\d+(?:[.,]\d+)?|[.,]\d+|\b(?:{_WORD}))"
POUND_FORCE_N = 4.4482216152605  # 1 lbf (exact, from the pound and standard gravity)
INCH_M = 0.0254
_LENGTH = {"m": 1.0, "metre": 1.0, "meter": 1.0, "cm": 0.01, "centimetre": 0.01,
           "centimeter": 0.01, "mm": 0.001, "millimetre": 0.001, "millimeter": 0.001,
           "in": INCH_M, "inch": INCH_M, "inches": INCH_M}
_FORCE = {"n": 1.0, "newton": 1.0, "kn": 1000.0, "kilonewton": 1000.0, "mn": 0.001,
          "millinewton": 0.001, "lbf": POUND_FORCE_N, "pound force": POUND_FORCE_N,
          "pound of force": POUND_FORCE_N}
_TIME = {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "ms": 0.001, "msec": 0.001,
         "millisecond": 0.001}
_LENGTHS = r"m|metres?|meters?|cm|centimetres?|centimeters?|mm|millimetres?|millimeters?"
# inches only after a force or before a time ("2 lbf/in", "4 in/s"): alone "in" is a word
_RATE_LENGTHS = rf"{_LENGTHS}|in|inch(?:es)?"
_FORCES = (r"kN|mN|N|kilonewtons?|millinewtons?|newtons?|lbf|pounds?[- ]force|"
           r"pounds?\s+of\s+force")
_TIMES = r"ms|msecs?|milliseconds?|s|secs?|seconds?"
_PER = r"\s*(?:/|per|an?|each)\s*"
# one pattern, the most specific units first: N/m before N, m/s before m
QUANTITY = re.compile(
    rf"{_NUMBER}\s*(?:-\s*)?(?:"
    rf"(?P<stiffness>(?P<sf>{_FORCES}){_PER}(?P<sl>{_RATE_LENGTHS}))\b|"
    rf"(?P<speed>(?P<vl>{_RATE_LENGTHS}){_PER}(?P<vt>{_TIMES}))\b|"
    rf"(?P<force>{_FORCES})\b(?!\s*[·*-]?\s*m\b)|"
    rf"(?P<time>{_TIMES})\b)", re.IGNORECASE)
# a time in words ("a second", "two seconds") states a limit only after a limit word
# ("within a second", "under two seconds") or after the time it limits, named as a heading
# ("Target reach time: a quarter of a second")
LIMIT = re.compile(r"\b(?:within|under|in|below|less than|at most|no more than|inside|max|"
                   r"maximum|limit|budget|by|than)\s*$|\btime\s*[:=]\s*$", re.IGNORECASE)
# ... or after it ("half a second, tops")
LIMIT_AFTER = re.compile(r"^\s*,?\s*(?:tops|max|maximum|at most|at the most|or less|or under|"
                         r"or lower|or below|is\s+the\s+(?:budget|limit|maximum))\b",
                         re.IGNORECASE)
# "a reach takes 3 seconds": how long it takes now, not a limit ("if the reach takes more than
# 0.5 s we fail" still sets one; written after test15 was read)
MEASURED = re.compile(r"\b(?:takes|took|taking|lasts|lasted)\s*$", re.IGNORECASE)
IDIOM = re.compile(r"\b(?:wait|hang on|hold on|just)\s*$", re.IGNORECASE)
# "pressing for more than half a second", "wobbles for 2 s": a duration, not the reach's limit
DURATION = re.compile(r"\bfor\s+(?:more\s+than|over|longer\s+than|at\s+least|about|around|"
                      r"roughly|up\s+to)?\s*$", re.IGNORECASE)
NAMES = {"stiffness": "stiffness_n_per_m", "speed": "speed_m_s", "force": "force_n",
         "time": "time_s"}


@dataclass(frozen=True)
class StatedThreshold:
    """A threshold a task states: its ``Thresholds`` field, value in SI units, and the words."""

    name: str
    value: float
    phrase: str


def _unit(table: dict[str, float], word: str) -> float:
    word = re.sub(r"[\s-]+", " ", word.lower()).replace("pounds", "pound")  # "pounds-force"
    if word in table:
        return table[word]
    return table[word.rstrip("s")]


def _number(text: str) -> float:
    text = text.lower()
    if text in WORDS:
        return WORDS[text]
    if re.fullmatch(r"\d{1,3}(?:,\d{3})+", text):  # 1,500: thousands
        return float(text.replace(",", ""))
    return float(text.replace(",", "."))


def stated_thresholds(text: str) -> list[StatedThreshold]:
    """Every number with a force, time, stiffness or speed unit in ``text``, in order."""
    found = []
    for m in QUANTITY.finditer(text):
        word = m["number"].lower()
        # "costs a second", "took four seconds", "one second or ten": no limit is stated
        if (word in ("a", "an") or word in WORDS and m["time"]) and not (
                LIMIT.search(text[: m.start()]) or LIMIT_AFTER.search(text[m.end():])):
            continue
        if word == "one" and IDIOM.search(text[: m.start()]):
            continue  # "wait one second" is not a time
        if m["time"] and (DURATION.search(text[: m.start()]) or MEASURED.search(text[: m.start()])):
            continue  # "for more than half a second", "it takes 3 s": how long something lasts
        n = _number(m["number"])
        if m["stiffness"]:
            value, kind = n * _unit(_FORCE, m["sf"]) / _unit(_LENGTH, m["sl"]), "stiffness"
        elif m["speed"]:
            value, kind = n * _unit(_LENGTH, m["vl"]) / _unit(_TIME, m["vt"]), "speed"
        elif m["force"]:
            if word in WORDS and m["force"] in ("n", "mn", "Mn", "MN"):
                continue  # a number word before "n" or "mn" is not a force
            value, kind = n * _unit(_FORCE, m["force"]), "force"
        else:
            if m["time"].lower() == "s" and word in WORDS:
                continue  # "a s" is not a time
            value, kind = n * _unit(_TIME, m["time"]), "time"
        found.append(StatedThreshold(NAMES[kind], value, m.group(0).strip()))
    return found


def strictest(stated: list[StatedThreshold]) -> dict[str, StatedThreshold]:
    """Per threshold, the smallest value stated."""
    best: dict[str, StatedThreshold] = {}
    for s in stated:
        if s.name not in best or s.value < best[s.name].value:
            best[s.name] = s
    return best


def threshold_scores(items: list[dict]) -> dict:
    """On texts annotated with the thresholds they state (``"thresholds": {name: value}``, an
    empty mapping for a number that is no threshold, "3 cm away"): how many of those that state
    one are read into exactly the right thresholds, and every text (annotated or not) where
    something else was read."""
    stating = [i for i in items if i.get("thresholds")]
    wrong = []
    for item in items:
        read = {n: t.value for n, t in strictest(stated_thresholds(item["text"])).items()}
        want = {n: float(v) for n, v in item.get("thresholds", {}).items()}
        if set(read) != set(want) or any(abs(read[n] - want[n]) > 1e-9 * max(1.0, want[n])
                                         for n in want):
            wrong.append({"text": item["text"], "want": want, "read": read})
    right = sum(1 for i in stating if i["text"] not in {w["text"] for w in wrong})
    return {"n_stating": len(stating), "read_right": right,
            "share_right": right / len(stating) if stating else float("nan"),
            "wrong": wrong}
