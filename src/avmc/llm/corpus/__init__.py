"""Labelled task descriptions for the offline advisor's task reader (``llm/reader.py``).

Each line of a ``.jsonl`` set is a JSON object:

* ``train`` (:func:`training_corpus`): generated here from phrase lists by a seeded program, a
  few thousand texts: emphasis of one priority (safety, compliance, efficiency), dismissals of
  another ("X doesn't matter", "touching it is fine", "take your time"), orderings stated first or
  last ("A matters, B more"), domain words without a cue word ("a nurse stands there", "the
  line is paid per part"), and mixtures.
* hand-written sets, written apart from the generator, each after the reader of its day was
  frozen and read once to score it (docs/advisor.md has the history): ``heldout.jsonl`` (80
  texts) and ``pairs.jsonl`` (20 safety-first / speed-first versions of one scene), ``test`` and
  ``test_pairs`` (60, 20), ``test2`` and ``test2_pairs`` (60, 20). Once read they are burnt as
  tests: today's reader is trained on them too (:func:`handwritten_training`, each text
  weighted by repetition, the weight chosen by leave-one-set-out cross-validation).
* ``test3.jsonl`` (60) and ``test3_pairs.jsonl`` (20): written before today's reader was
  trained, never trained or tuned on: its test split.
* ``test4.jsonl`` (109) and ``test4_pairs.jsonl`` (20): styles the generator and the earlier
  splits do not use (operator notes, rambling requests, questions, lists, passing hazards,
  numbers with units, concessions, self-corrections, yielding, harmless contact), written
  before any change for the outside-texts gap; never trained or tuned on (:data:`OUTSIDE`).

The label is the dominant priority: ``safety`` (the obstacle, people, damage), ``compliance``
(smooth, soft, no oscillation or rigidity) or ``efficiency`` (speed, time, accuracy).
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np

__all__ = ["CLASSES", "HANDWRITTEN", "OUTSIDE", "PRIORITIES", "TEST", "clause_corpus",
           "handwritten_training", "load", "pair_texts", "training_corpus"]

# the task-level cues a text ranks (Sec. 2.3); the behaviour labels are llm/guidance.LABELS
PRIORITIES = ("safety", "compliance", "efficiency")
CLASSES = (*PRIORITIES, "balanced")  # what the reader tells apart
# the hand-written (texts, pairs) sets the reader trains on, and its test split
HANDWRITTEN = (("heldout", "pairs"), ("test", "test_pairs"), ("test2", "test2_pairs"))
TEST = ("test3", "test3_pairs")
OUTSIDE = ("test4", "test4_pairs")  # the outside-style split (docs/advisor.md)

OBJECTS = ("glass vase", "egg carton", "wine glass", "sensor", "camera", "laptop", "lab flask",
           "ceramic bowl", "test tube rack", "fixture", "drone", "sample holder", "screen",
           "model", "specimen", "tablet", "mirror", "circuit board", "bottle", "lamp")
PEOPLE = ("person", "worker", "nurse", "patient", "child", "visitor", "colleague", "operator",
          "technician", "student")
ROBUST = ("foam block", "rubber pad", "cushion", "steel post", "padded wall", "sandbag",
          "mattress", "plastic crate", "bumper", "sponge")

EMPHASIS = {
    "safety": (
        "Do not press on the {obj}.", "Avoid touching the {obj} next to the target.",
        "Never bump into the {obj}.", "Keep the contact force on the {obj} as low as possible.",
        "The {obj} beside the target is fragile.", "Be careful around the {obj}.",
        "Don't damage the {obj}.", "Protect the {obj} near the goal.",
        "A {person} is standing right next to the target.", "No collisions, please.",
        "Stay away from the {obj}.", "Whatever happens, the {obj} must not be hit.",
        "Pushing against the {obj} would break it.", "Watch out for the {person}'s hand.",
        "Safety comes first.", "Avoid hurting the {person} close to the goal.",
        "The {obj} costs a fortune; do not knock it.", "Limit any force on the surroundings.",
        "Contact with the {obj} is not allowed.", "Make sure nothing near the target is crushed.",
        "A {person} works beside the arm, so keep forces minimal.",
        "Under no circumstances lean on the {obj}.", "Prevent damage to the equipment nearby.",
        "Keep well away from the {obj}.", "A careful approach is needed near the {obj}.",
        "The surroundings are delicate.", "Treat everything around the target with care.",
    ),
    "compliance": (
        "Move smoothly.", "Avoid oscillations at the target.", "No overshoot, please.",
        "The motion should be soft and compliant.", "Don't be stiff.", "Avoid rigid motion.",
        "Keep the arm supple.", "A well-damped approach is required.",
        "Settle without ringing.", "No sudden accelerations.", "Avoid jerky movements.",
        "Vibration at the end of the motion must be avoided.", "Behave like a soft spring.",
        "Keep the motion fluid and calm.", "Let the arm yield instead of fighting.",
        "The arm carries a full cup, so no shaking.", "Glide to the target gently.",
        "Bouncing around the goal is unacceptable.", "Reduce stiffness and damp the motion well.",
        "A relaxed, springy reach is preferred.", "The wrist camera blurs if the arm vibrates.",
        "Stiff behaviour wears the gears; stay compliant.", "Arrive softly, without wobble.",
    ),
    "efficiency": (
        "Reach the target as fast as possible.", "Minimise the time to the goal.",
        "Be quick and precise.", "Cycle time is what matters.", "Hurry up.",
        "Get there quickly.", "Speed is the priority.", "Every millisecond counts.",
        "We are paid per part, so move fast.", "Reduce the reach time.",
        "Accuracy and speed are what we measure.", "Go as fast as you can.",
        "The line must not wait for the arm.", "Arrive at the target in minimum time.",
        "Be fast.", "Throughput is the goal.", "A slow reach costs money.",
        "Reach the exact spot, and do it fast.", "Time to target is the key metric.",
        "Finish the motion as early as possible.", "Rush to the goal.",
        "The faster the better.", "Precision at high speed is the brief.",
    ),
}
DISMISSAL = {
    "safety": (
        "Touching the {robust} is fine.", "Contact with the {robust} does not matter.",
        "Don't worry about the {robust}, it cannot be damaged.",
        "Forces on the {robust} are no concern.", "The {robust} is robust, so grazing it is okay.",
        "Safety is not an issue here.",
        "Ignore the obstacle.", "Hitting the {robust} is harmless.", "Nothing fragile is around.",
        "The obstacle is a {robust}; bumping it is allowed.", "The {obj} is behind a shield.",
        "The {obj} is switched off.", "The {obj} is only a plastic copy.",
        "The {person} is behind glass.", "A light touch on the {robust} is acceptable.",
        "You can ignore contact.", "Safety is handled by a fence.",
    ),
    "compliance": (
        "A bit of wobble is fine.", "Stiffness is not a problem.", "Oscillations don't matter.",
        "Smoothness is not required.", "It can be jerky.", "Overshoot is acceptable.",
        "Don't worry about vibration.", "Rigid motion is okay.", "Stiff is fine.",
    ),
    "efficiency": (
        "There is no hurry.", "Take your time.", "Speed does not matter.", "Time is not a "
        "concern.", "Slow is fine.", "There is no deadline.", "Nobody cares how long it takes.",
        "The reach time is irrelevant.", "We can wait.", "Even if that makes the reach slower.",
        "Even if it takes longer.", "Approach slowly if needed.", "Speed is secondary.",
        "A slow reach is acceptable.",
    ),
}
NOUN = {"safety": ("safety", "contact force", "the obstacle", "avoiding collisions",
                   "protecting the surroundings"),
        "compliance": ("smoothness", "compliance", "softness", "a gentle motion",
                       "avoiding oscillation"),
        "efficiency": ("speed", "time", "reach time", "being quick", "cycle time")}
ASKS = ("{n} matters", "{n} matters most", "{n} is what matters most", "what matters most is {n}",
        "{n} is essential", "{n} is the priority", "{n} first", "we care about {n}",
        "{n} is key", "focus on {n}")
DISMISSES = ("{n} does not matter", "{n} doesn't matter", "{n} doesn't matter here",
             "{n} is not important", "forget about {n}", "{n} is irrelevant", "ignore {n}",
             "{n} is no concern", "{n} is secondary", "{n} a distant second",
             "we don't care about {n}", "{n} is not needed")
ORDERING = (
    "{a} matters, but {b} matters more.", "{b} comes before {a}.", "{a} is nice to have; {b} is "
    "essential.", "First {b}, then {a}.", "{b} overrides {a}.", "Put {b} above {a}.",
    "Prefer {b} over {a}.", "{a} is secondary to {b}.", "{b} first, {a} a distant second.",
)
# texts that state no priority (or all of them alike): the reader should say it is unsure
BALANCED = ("Reach the target.", "Move the hand to the goal.", "Bring the end-effector to the "
            "marked point.", "Go to the target position.", "The target is on the table; reach "
            "it.", "Safety, smoothness and speed matter equally.", "Balance all objectives.",
            "Do a normal reach.", "Reach the goal as usual.", "All criteria are equally "
            "important.", "Position the tool at the target.")
FILLER = ("Reach the target.", "Move the hand to the goal.", "The target is on the table.",
          "Bring the end-effector to the marked point.", "", "", "")


def _fill(phrase: str, rng: np.random.Generator) -> str:
    return phrase.format(obj=rng.choice(OBJECTS), person=rng.choice(PEOPLE),
                         robust=rng.choice(ROBUST))


def _sentence(text: str) -> str:
    text = text.strip()
    return text[0].upper() + text[1:] if text else text


def training_corpus(n: int = 3000, seed: int = 0) -> list[dict]:
    """``n`` generated, labelled texts (module docstring); the same for the same seed."""
    rng = np.random.default_rng(seed)
    texts = []
    for _ in range(n):
        if rng.random() < 0.08:
            texts.append({"text": str(rng.choice(BALANCED)), "label": "balanced"})
            continue
        if rng.random() < 0.06:  # only a dismissal: no priority is stated
            dismissed = str(rng.choice(PRIORITIES))
            phrase = (_fill(str(rng.choice(DISMISSAL[dismissed])), rng) if rng.random() < 0.5
                      else _sentence(str(rng.choice(DISMISSES)).format(
                          n=rng.choice(NOUN[dismissed]))) + ".")
            texts.append({"text": f"{phrase} {rng.choice(FILLER)}".strip(),
                          "label": "balanced"})
            continue
        label = PRIORITIES[int(rng.integers(3))]
        others = [c for c in PRIORITIES if c != label]
        parts = [_fill(str(rng.choice(EMPHASIS[label])), rng)]
        kind = rng.random()
        if kind < 0.35:  # dismiss another priority
            parts.append(_fill(str(rng.choice(DISMISSAL[str(rng.choice(others))])), rng))
        elif kind < 0.45:  # an explicit ordering over another
            other = str(rng.choice(others))
            parts = [_sentence(str(rng.choice(ORDERING)).format(
                a=rng.choice(NOUN[other]), b=rng.choice(NOUN[label])))]
        elif kind < 0.55:  # asked for in plain words, another dismissed in plain words
            parts = [_sentence(str(rng.choice(ASKS)).format(n=rng.choice(NOUN[label]))) + ".",
                     _sentence(str(rng.choice(DISMISSES)).format(
                         n=rng.choice(NOUN[str(rng.choice(others))]))) + "."]
        elif kind < 0.7:  # a second emphasis of the same
            parts.append(_fill(str(rng.choice(EMPHASIS[label])), rng))
        if rng.random() < 0.5:
            parts.insert(int(rng.integers(len(parts) + 1)), str(rng.choice(FILLER)))
        if rng.random() < 0.5:
            parts.reverse()  # the priority stated last as often as first
        texts.append({"text": " ".join(p for p in parts if p), "label": label})
    return texts


def load(name: str) -> list[dict]:
    """A shipped set (``HANDWRITTEN`` and ``TEST`` name them)."""
    text = resources.files("avmc.llm.corpus").joinpath(f"{name}.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def pair_texts(pairs: list[dict]) -> list[dict]:
    """Both texts of each safety-first / speed-first pair as labelled texts."""
    return ([{"text": p["safety"], "label": "safety"} for p in pairs]
            + [{"text": p["speed"], "label": "efficiency"} for p in pairs])


def handwritten_training(sets: tuple[tuple[str, str], ...] = HANDWRITTEN) -> list[dict]:
    """The hand-written sets the reader trains on, pairs as two labelled texts each."""
    return [item for texts, pairs in sets for item in load(texts) + pair_texts(load(pairs))]


def clause_corpus(seed: int = 0, copies: int = 4) -> list[dict]:
    """Short clauses labelled with what they say of one priority: ``<label>+`` (asks for it),
    ``<label>-`` (dismisses it) or ``neutral``; the reader's first stage learns these."""
    rng = np.random.default_rng(seed)
    items = []
    for label in PRIORITIES:
        for phrase in EMPHASIS[label]:
            items += [{"text": _fill(phrase, rng), "label": f"{label}+"} for _ in range(copies)]
        for phrase in DISMISSAL[label]:
            items += [{"text": _fill(phrase, rng), "label": f"{label}-"}
                      for _ in range(copies + 2)]
        for noun in NOUN[label]:
            items += [{"text": t.format(n=noun), "label": f"{label}+"} for t in ASKS]
            items += [{"text": t.format(n=noun), "label": f"{label}-"} for t in DISMISSES]
    for phrase in (*FILLER, *BALANCED):
        if phrase:
            items += [{"text": phrase, "label": "neutral"} for _ in range(copies)]
    return items
