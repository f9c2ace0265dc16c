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
* outside-style splits, in styles the generator and the earlier splits do not use (operator
  notes, rambling requests, questions, lists, passing hazards, numbers with units, concessions,
  self-corrections, yielding, harmless contact; e-mails, tags, metaphors; dialogues, work
  orders, typos, shouting; transcribed speech, "shall" specifications, analogies; chat threads,
  Given/When/Then, config comments, postmortems; signs, telegrams, dash lists, begging, cost
  comparisons; text-message slang, Q/A, contract clauses, scoring rules, grades, MoSCoW lists;
  mode/reason configs, multiple choice, reported speech, pros and cons, job ads, radio talk,
  tempo words, code-switching, arrows, comma decimals; commit messages, markdown headings, log
  lines, "You are a robot arm ...", trades, need / don't need; bug reports, checkboxes, star
  reviews, haiku, recipes, commentary, diaries, stage directions, imperial units):
  ``test4`` (109, 20 pairs) to ``test14`` (105, 20), each read once by the reader of its day and
  trained on now, like the sets above. Beside the tests, not in the wheel (the tests alone read
  them: ``tests/data/reader``): ``test15.jsonl`` (105) and ``test15_pairs.jsonl`` (20:
  blockers, post-its, voicemails, apologies, ultimatums, headlines, formal letters, offers,
  "X is lovely, but", speed words inside safety texts), read once by the fourteenth reader,
  and ``test16.jsonl`` (105) and ``test16_pairs.jsonl`` (20: forecasts, fortunes, orders, A/B
  variants, announcements, minutes, riddles, "go fast unless ..."), read once by the
  fifteenth, are not trained on (the shipped reader's whole-text weight was looked at on
  them). ``test17.jsonl`` (105) and ``test17_pairs.jsonl`` (20: user stories, sarcasm,
  prescriptions, TL;DR, limericks, FAQ entries, Yoda order, auction lots, surveys, letters to
  Santa, rhymes, true-or-false, "whereas"), written and committed before the shipped reader's
  change, read once by it and never trained or tuned on, is its outside score
  (:data:`OUTSIDE`). Texts that state a number with a unit carry the thresholds it sets
  (``"thresholds": {"force_n": 5}``; ``{}`` for a number that sets none).
* ``clauses.jsonl`` (:func:`written_clauses`): hand-written clauses, each labelled with what it
  says of one priority (``safety+`` asks for it, ``safety-`` dismisses it, ``neutral``),
  written from the misses of the read splits; the clause stage trains on them.

The label is the dominant priority: ``safety`` (the obstacle, people, damage), ``compliance``
(smooth, soft, no oscillation or rigidity) or ``efficiency`` (speed, time, accuracy).
"""

from __future__ import annotations

import json
import re
from importlib import resources

import numpy as np

__all__ = ["CLASSES", "HANDWRITTEN", "OUTSIDE", "PRIORITIES", "TEST", "clause_corpus",
           "handwritten_training", "load", "pair_texts", "training_corpus", "written_clauses"]

# the task-level cues a text ranks (Sec. 2.3); the behaviour labels are llm/guidance.LABELS
PRIORITIES = ("safety", "compliance", "efficiency")
CLASSES = (*PRIORITIES, "balanced")  # what the reader tells apart
# the hand-written (texts, pairs) sets the reader trains on, and its test split
HANDWRITTEN = (("heldout", "pairs"), ("test", "test_pairs"), ("test2", "test2_pairs"),
               ("test4", "test4_pairs"), ("test5", "test5_pairs"), ("test6", "test6_pairs"),
               ("test7", "test7_pairs"), ("test8", "test8_pairs"), ("test9", "test9_pairs"),
               ("test10", "test10_pairs"), ("test11", "test11_pairs"), ("test12", "test12_pairs"),
               ("test13", "test13_pairs"), ("test14", "test14_pairs"))
TEST = ("test3", "test3_pairs")
# the outside-style split the shipped reader is scored on (docs/advisor.md; in tests/data/reader
# with test15 and test16, which no reader is trained on: the package needs none of them); the
# earlier ones, test4 to test14, were read once each and are trained on now
OUTSIDE = ("test17", "test17_pairs")
# hand-written clauses, each labelled with what it says of one priority (``clause_corpus``)
WRITTEN_CLAUSES = "clauses"

OBJECTS = ("glass vase", "egg carton", "wine glass", "sensor", "camera", "laptop", "lab flask",
           "ceramic bowl", "test tube rack", "fixture", "drone", "sample holder", "screen",
           "model", "specimen", "tablet", "mirror", "circuit board", "bottle", "lamp",
           "hard drive", "telescope", "pottery", "aquarium", "stained glass", "museum piece",
           "oscilloscope", "petri dish", "light bulb", "vial",
           # everyday fragile and valuable things, written after test9 and kept only where no
           # word of theirs occurs in test9 (so it tests the idea, not the words)
           "chandelier", "snow globe", "houseplant", "wristwatch", "pair of glasses",
           "terrarium", "ice sculpture", "orchid", "gingerbread house", "house of cards",
           "hearing aid", "soufflé", "cello", "thermometer", "x-ray plate", "optical fibre",
           "prism", "mercury barometer", "seismometer", "hourglass", "wedding cake",
           "sandcastle", "origami crane", "server rack", "satellite dish", "jewellery box",
           "saxophone", "keyboard", "projector")
PEOPLE = ("person", "worker", "nurse", "patient", "child", "visitor", "colleague", "operator",
          "technician", "student", "toddler", "baby", "dog", "surgeon", "customer", "pet",
          "puppy", "kitten", "rabbit", "bird", "hamster", "infant", "elderly man",
          "grandfather", "pregnant woman", "jogger", "guide dog", "parrot", "schoolboy",
          "intern", "pilot", "farmer", "chef", "goldfish", "pony", "ferret", "engineer",
          "tourist", "man in a wheelchair", "newborn")
ROBUST = ("foam block", "rubber pad", "cushion", "steel post", "padded wall", "sandbag",
          "mattress", "plastic crate", "bumper", "sponge",
          # things that take a knock, chosen as the lists above
          "old rag", "pile of rags", "yoga ball", "hay bale", "tennis ball", "stuffed toy",
          "bath towel", "blanket", "duvet", "coil of rope", "plastic bucket", "tarpaulin",
          "brick", "log", "inflatable", "old rug", "doormat", "sofa cushion", "newspaper",
          "ball of cotton wool", "felt pad", "plush toy", "wooden stool", "cast-iron weight",
          "bale of cloth", "sack of potatoes", "plastic chair", "exercise ball", "styrofoam",
          "cork board", "laundry basket", "kettlebell", "anvil")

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
        # the scene alone, stated as a fact
        "The {obj} beside the target is the only one we have.",
        "A {person}'s hand rests next to the target.", "A {person} leans over the bench.",
        "The {obj} next to the goal cracks easily.", "There is a {person} right by the target.",
        "The {obj} near the target is irreplaceable.", "A {person} is asleep beside the goal.",
        "Could you make sure you don't bump the {obj}?", "Keep the force on the {obj} tiny.",
        "The {obj} would shatter if touched.", "Mind the {person}.",
        "Keep the force on the {obj} under {force} N.", "The {obj} breaks at {force} N.",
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
        # compliance as yielding
        "Give way when pushed.", "Yield to any resistance.",
        "Comply if the operator guides the arm by hand.",
        "Conform to the surface instead of pushing into it.", "Keep a soft, springy touch.",
        "Let a person push the arm aside easily.", "Don't fight contact; comply with it.",
        "The arm holds a full glass of water; don't spill it.", "Be less rigid than last time.",
        "It felt as stiff as a rod; loosen up.", "Back off softly when something resists.",
        "Keep the stiffness below {stiffness} N/m.", "No stiffer than {stiffness} N/m.",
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
        # contact declared harmless
        "Touching the {robust} does no harm.", "Bumping the {robust} is no problem.",
        "Grazing the {robust} won't hurt anything.", "The {robust} can take a knock.",
        "Nothing breakable is nearby.", "The cell is fenced off and empty.",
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
        # negated urgency
        "No need to rush.", "There's no time pressure.", "No rush at all.",
        "It doesn't have to be quick.", "Don't rush it.", "Speed is not the point.",
        "We are not in a hurry today.", "Go slow.", "Take it slow.", "Nice and slow.",
        "Slow down.", "Slowly does it.",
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
             "we don't care about {n}", "{n} is not needed", "{n} is a low priority",
             "{n} is low on the list", "{n} is the least of our worries")
ORDERING = (
    "{a} matters, but {b} matters more.", "{b} comes before {a}.", "{a} is nice to have; {b} is "
    "essential.", "First {b}, then {a}.", "{b} overrides {a}.", "Put {b} above {a}.",
    "Prefer {b} over {a}.", "{a} is secondary to {b}.", "{b} first, {a} a distant second.",
    "{b} is more important than {a}.", "{b} matters more than {a}.",
    "{b} counts for more than {a}.",
)
# texts that state no priority (or all of them alike): the reader should say it is unsure
BALANCED = ("Reach the target.", "Move the hand to the goal.", "Bring the end-effector to the "
            "marked point.", "Go to the target position.", "The target is on the table; reach "
            "it.", "Safety, smoothness and speed matter equally.", "Balance all objectives.",
            "Do a normal reach.", "Reach the goal as usual.", "All criteria are equally "
            "important.", "Position the tool at the target.")
# the task itself, stated without a priority: neutral clauses
TASK_ONLY = ("Move to the target.", "Reach for the cup.", "Pick up the part.", "Go to bin 4.",
             "Place the tool at the goal.", "Target reached.", "Reach target.",
             "Move the arm to the marked spot.", "Bring the gripper to the tray.",
             "Checklist.", "Requirements.", "Priorities.", "Items.", "Note.", "Operator note.",
             "Heads up.", "By the way.", "FYI.")
FILLER = ("Reach the target.", "Move the hand to the goal.", "The target is on the table.",
          "Bring the end-effector to the marked point.", "", "", "")


def _fill(phrase: str, rng: np.random.Generator) -> str:
    return phrase.format(obj=rng.choice(OBJECTS), person=rng.choice(PEOPLE),
                         robust=rng.choice(ROBUST), force=rng.choice((2, 5, 8, 10, 15, 30)),
                         stiffness=rng.choice((100, 150, 250, 300, 500)),
                         time=rng.choice((0.3, 0.5, 0.8, 1, 2)), ms=rng.choice((300, 500, 800)))


# the discourse shapes that rank one wish over another (llm/discourse.py weighs them): a
# wish granted then outranked, withdrawn, or put below an emphasis
HEDGED = ("{n} would be nice", "{n} is a bonus", "{n} would help", "{n} is nice to have",
          "ideally, {n} too", "{n} helps, sure", "if you can, {n} as well", "{n} is welcome")
OUTRANK = ("but {e}", "but the main thing: {e}", "still, {e}", "that said, {e}",
           "but above all, {e}", "however, what really counts: {e}", "but mostly, {e}")
CORRECT = ("Actually, scratch that: {e}", "On second thought, {e}", "No wait, {e}",
           "Hmm, no. {e}", "Forget that; {e}", "Actually, {e}", "Never mind that, {e}")
EMPHASISE = ("Above all, {e}", "Most importantly, {e}", "More than anything, {e}",
             "What matters most: {e}", "The main thing is this: {e}")


def _lower(text: str) -> str:
    first = text.split(" ", 1)[0]
    return text if len(first) > 1 and first.isupper() else text[:1].lower() + text[1:]


def _ranked(label: str, other: str, rng: np.random.Generator) -> str:
    """A text that states ``other`` first and ranks ``label`` above it."""
    def ask(priority: str) -> str:
        return _fill(str(rng.choice(EMPHASIS[priority])), rng)

    kind = rng.random()
    if kind < 0.4:
        granted = str(rng.choice(HEDGED)).format(n=rng.choice(NOUN[other]))
        return _sentence(f"{granted}, {str(rng.choice(OUTRANK)).format(e=_lower(ask(label)))}")
    if kind < 0.7:
        return f"{ask(other)} {str(rng.choice(CORRECT)).format(e=_lower(ask(label)))}"
    if kind < 0.85:
        return f"{ask(other)} {str(rng.choice(EMPHASISE)).format(e=_lower(ask(label)))}"
    return _sentence(f"even if {str(rng.choice(NOUN[other]))} suffers, {_lower(ask(label))}")


def _ranked_text(label: str, other: str, rng: np.random.Generator) -> str:
    """:func:`_ranked` with each sentence capitalised."""
    return re.sub(r"([.!?]\s+)([a-z])", lambda m: m[1] + m[2].upper(),
                  _ranked(label, other, rng))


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
        if rng.random() < 0.06:  # only a dismissal: no priority stated, except that contact
            # declared harmless means "go for the target" (efficiency)
            dismissed = str(rng.choice(PRIORITIES))
            phrase = (_fill(str(rng.choice(DISMISSAL[dismissed])), rng) if rng.random() < 0.5
                      else _sentence(str(rng.choice(DISMISSES)).format(
                          n=rng.choice(NOUN[dismissed]))) + ".")
            texts.append({"text": f"{phrase} {rng.choice(FILLER)}".strip(),
                          "label": "efficiency" if dismissed == "safety" else "balanced"})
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
        elif kind < 0.65:  # a second emphasis of the same
            parts.append(_fill(str(rng.choice(EMPHASIS[label])), rng))
        elif kind < 0.85:  # another wish stated first, then outranked (not reversed)
            texts.append({"text": _ranked_text(label, str(rng.choice(others)), rng),
                          "label": label})
            continue
        if rng.random() < 0.5:
            parts.insert(int(rng.integers(len(parts) + 1)), str(rng.choice(FILLER)))
        if rng.random() < 0.5:
            parts.reverse()  # the priority stated last as often as first
        texts.append({"text": " ".join(p for p in parts if p), "label": label})
    return texts


def load(name: str) -> list[dict]:
    """A shipped set (``HANDWRITTEN``, ``TEST`` and ``clauses``: what ``avmc train-reader``
    trains and scores on)."""
    text = resources.files("avmc.llm.corpus").joinpath(f"{name}.jsonl").read_text(encoding="utf-8")
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def pair_texts(pairs: list[dict]) -> list[dict]:
    """Both texts of each safety-first / speed-first pair as labelled texts."""
    return ([{"text": p["safety"], "label": "safety"} for p in pairs]
            + [{"text": p["speed"], "label": "efficiency"} for p in pairs])


def handwritten_training(sets: tuple[tuple[str, str], ...] = HANDWRITTEN) -> list[dict]:
    """The hand-written sets the reader trains on, pairs as two labelled texts each."""
    return [item for texts, pairs in sets for item in load(texts) + pair_texts(load(pairs))]


# compliance as yielding: the arm gives way to what pushes it (a person in the sentence does
# not make it a safety text)
YIELD = ("give way", "yield", "comply", "give", "back off", "let itself be pushed aside",
         "go along with the push", "not resist", "not fight it", "move out of the way softly")
PUSHES = ("when pushed", "when a {person} pushes it", "when it touches the wall",
          "if someone leans on it", "when the {person} guides it by hand",
          "when it meets resistance", "if a {person} walks into it", "on contact with the table")


# polarity families for the clause stage: the same thing asked for or dismissed, so the reader
# learns what "no", "fine", "don't worry" do to it rather than which nouns it met
THINGS = {
    "safety": ("contact", "touching the {obj}", "bumping the {obj}", "pressing on the {obj}",
               "hitting the {obj}", "a collision", "knocking the {obj} over",
               "any force on the {obj}", "grazing the {person}", "leaning on it",
               "touching it", "pressing on it", "incidents", "accidents",
               "incidents with the {person}"),
    "compliance": ("wobble", "shaking", "overshoot", "vibration", "ringing", "bouncing",
                   "jerky motion", "stiffness", "oscillation", "sloshing"),
    "efficiency": ("delay", "a slow reach", "wasted time", "dawdling", "a long cycle",
                   "lost seconds", "sluggishness", "a sluggish arm", "idle time"),
}
AVOIDS = ("no {t}", "without {t}", "avoid {t}", "{t} must be avoided", "there must be no {t}",
          "keep {t} to zero", "{t} is not acceptable", "{t} is the one thing to avoid",
          "make sure there is no {t}", "{t} is unacceptable",
          # written after test14 was read: absence said with "excuse" and "zero"
          "there's no excuse for {t}", "zero {t}", "there is no excuse for {t}")
ALLOWS = ("{t} is fine", "a bit of {t} is okay", "{t} doesn't matter", "don't worry about {t}",
          "{t} is acceptable", "some {t} is no problem", "{t} does no harm", "{t} is allowed",
          "nobody minds {t}", "{t} is harmless here")
INTACT = ("the {obj} stays untouched", "leave the {obj} untouched", "the {obj} must stay intact",
          "keep the {obj} intact", "the {obj} must not get a scratch", "the {obj} stays whole")
HURRY = ("rush", "hurry", "be quick", "race", "speed up")
NO_HURRY = ("no need to {v}", "don't {v}", "you don't have to {v}", "there is no reason to {v}",
            "no one needs you to {v}")
DO_HURRY = ("please {v}", "you need to {v}", "{v}, we are late", "we need you to {v}")
# the scene stated as a fact: a fragile thing or a person near the target asks for safety, a
# robust one or an empty cell dismisses it (the polarity comes from what is there)
SCENE = ("there's a {x} right beside it", "a {x} is sitting beside the goal",
         "the {x} is next to the target", "a {x} is close to the target",
         "by the way, there is a {x} near the goal", "a {x} lies right by the target",
         "the target is next to a {x}", "there is a {x} on the way")
NOTHING_THERE = ("nothing near the target can break", "nothing fragile is around",
                 "there is nothing breakable here", "nothing in the cell can be hurt",
                 "nobody is near the target", "the cell is empty",
                 # "no X" where X is what could be hurt says nothing is there ("no collisions"
                 # asks for safety, "no hazards" dismisses it)
                 "no hazards", "there are no hazards", "no people around", "no people in the cell",
                 "no humans nearby", "no one around", "no obstacles to worry about", "cell clear",
                 "no breakables", "no fragile parts anywhere")
# "don't slow down": a negated slowness asks for speed
SLOWNESS = ("slow down", "hold back", "dawdle", "hesitate", "take your time", "linger")
# asking for more of a quality: "a bit more springy", "less rigid", "calm it down"
MORE_OF = {"compliance": ("a bit more springy", "more compliant", "less rigid", "softer",
                          "calmer", "less stiff", "smoother", "more relaxed"),
           "safety": ("more careful", "more cautious", "gentler with the {obj}",
                      "further from the {obj}"),
           "efficiency": ("faster", "quicker", "a bit snappier", "less sluggish")}
ASK_MORE = ("can it be {m}?", "could you make it {m}", "be {m}", "it should be {m}",
            "make it {m}, please", "we need it {m}")
MADE_TO_HIT = ("the {robust} is made to be hit", "the {robust} is there to take hits",
               "the {robust} is meant for contact", "the {robust} is built to be bumped")

# how the arm should move, said of the motion itself ("the arm runs flat out", "go slowly",
# "smoothly, please"): a manner asks for its priority or, slowness and stiffness, dismisses one
MANNERS = {
    "efficiency+": ("fast", "quickly", "flat out", "at full speed", "briskly", "in no time",
                    "without delay", "promptly", "at top speed", "like a shot", "rapidly"),
    "efficiency-": ("slowly", "leisurely", "at a crawl", "without hurrying", "at a gentle pace",
                    "unhurriedly", "at walking pace"),
    "compliance+": ("smoothly", "softly", "fluidly", "gracefully", "without a jolt", "springily",
                    "like a feather", "without bouncing", "in one continuous glide"),
    "compliance-": ("stiffly", "rigidly", "like a rigid rod"),
    "safety+": ("carefully", "cautiously", "well clear of the {obj}", "with care around the {obj}",
                "at a safe distance from the {person}", "keeping away from the {person}"),
    "safety-": ("straight through the {robust}", "right over the {robust}",
                "through the {robust} if it is in the way"),
}
MANNER_FRAMES = ("the arm {vs} {m}", "it should {v} {m}", "{v} {m}", "I want it to {v} {m}",
                 "make it {v} {m}", "we need it to {v} {m}", "{m}, please", "let it {v} {m}",
                 "the arm has to {v} {m}")
MANNER_VERBS = ("move", "run", "go", "reach the goal", "arrive", "travel", "come in")

# how people describe the motion they want, or the fault they complain of ("the motion should
# be snappy", "it's far too sluggish", "move like a cheetah"; a fault named asks for its
# opposite), what a knock would cost ("one knock and the lamp is ruined"), polite requests
# ("would you mind avoiding the tea set") and deadlines by an image ("beat the buzzer").
# Written after test10 was read; new words that occur in test11 were dropped before it was read
QUALITIES = {
    "efficiency+": ("snappy", "brisk", "zippy", "nimble", "swift", "speedy", "rapid", "prompt",
                    "lively", "energetic", "punchy", "crisp", "zappy", "like a cheetah",
                    "like a greyhound", "like a racing car", "like a bullet train",
                    "like a hare", "like a falcon", "like a rocket"),
    "compliance+": ("silky", "buttery", "pliant", "elastic", "velvety", "graceful", "mellow",
                    "unhurried and even", "limber", "like silk", "like a dancer",
                    "like a ballerina", "like a pillow"),
    "safety+": ("cautious", "mindful", "wary", "considerate", "attentive", "circumspect",
                "respectful of the {obj}", "like a guest in a museum", "like a surgeon"),
}
COMPLAINTS = {  # a fault named asks for its opposite
    "efficiency+": ("sluggish", "lethargic", "lazy", "hesitant", "timid", "ponderous",
                    "like a snail", "like a tortoise", "like a glacier", "like molasses",
                    "like a pensioner on ice", "like a slug"),
    "compliance+": ("shaky", "juddery", "jittery", "wooden", "rattly", "abrupt", "harsh",
                    "clunky", "brittle", "like a piston", "like a pneumatic drill",
                    "like a rod", "like a metronome", "like a sewing machine"),
    "safety+": ("careless", "reckless", "clumsy", "rough", "heavy-handed", "ham-fisted",
                "pushy", "aggressive near the {obj}", "like a bull in a china shop",
                "like a wrecking ball", "like a bowling ball", "like a bulldozer"),
}
QUALITY_FRAMES = ("the motion should be {q}", "make it {q}", "be {q}", "I want it {q}",
                  "keep it {q}", "{q}, please", "the reach has to be {q}", "nice and {q}",
                  "it needs to be {q}", "we want the arm {q}")
IMAGE_FRAMES = ("move {q}", "it should move {q}", "the arm should go {q}", "{q}, please",
                "I want it to move {q}", "make it move {q}", "be {q}")
COMPLAINT_FRAMES = ("it's too {q}", "the motion is overly {q}", "stop being so {q}",
                    "the arm is far too {q}", "it's so {q}", "less {q}, please",
                    "the reach is much too {q}", "why is it so {q}", "too {q}")
IMAGE_COMPLAINT_FRAMES = ("right now the arm moves {q}", "stop moving {q}",
                          "no more moving {q}", "it currently goes {q}",
                          "it moves {q}, which we can't have")
COSTS = ("a week of repairs", "an incident report", "a month's budget", "my weekend",
         "an awkward phone call", "the whole experiment", "a new one", "a lawsuit",
         "a trip to hospital")
CONSEQUENCES = ("one knock and the {obj} is ruined", "a bump means a new {obj}",
                "if the {obj} gets hit, that's {cost}", "hitting the {obj} would cost {cost}",
                "the {obj} jams at the slightest touch", "touch the {obj} and it's {cost}",
                "{cost} if the {obj} is knocked", "the {obj} chips if you look at it wrong",
                "a scratch on the {obj} means {cost}", "bumping the {person} would mean {cost}",
                "the {obj} topples at a nudge")
HARMLESS = ("if the {robust} gets hit, nothing happens",
            "knocking the {robust} over costs us nothing", "a dent in the {robust} is no loss",
            "the {robust} won't mind a bump", "nobody will cry over the {robust}",
            "the {robust} has survived worse")
POLITE = ("would you mind {g}", "would you mind terribly {g}", "do you mind {g}",
          "I'd appreciate {g}", "could you try {g}", "I'd be grateful for you {g}",
          "would it be possible to try {g}", "if you'd be so kind as to try {g}")
GERUNDS = {"safety+": ("avoiding the {obj}", "keeping clear of the {obj}",
                       "steering around the {person}", "not touching the {obj}",
                       "giving the {obj} a wide berth", "staying away from the {person}"),
           "compliance+": ("damping the wobble", "easing off the stiffness",
                           "being a little softer", "taking the jolt out of the approach",
                           "calming the ending"),
           "efficiency+": ("hurrying up", "picking up the pace", "getting there sooner",
                           "cutting the reach time", "moving a bit faster")}
DEADLINES = ("be at the target before the bell", "the arm has to be there before the whistle",
             "when the bell rings it should already be done", "beat the buzzer",
             "finish before the timer runs out", "be there by the time I blink",
             "be done before the conveyor moves on", "arrive before the next part comes")


# time pressure, absent or present: "no deadline today" dismisses speed as "there is no
# deadline" does (the adapter had learnt "no" + a time word from "no delay" / "no wasted time",
# which ask for speed, and read the short dismissals as speed requests; found after test13 was
# read, written after test14 was written and before it was read; new words occurring in
# test14 dropped)
PRESSURES = ("deadline", "time pressure", "hurry", "rush", "time limit", "pressure")
NO_PRESSURE = ("no {p} today", "there is no {p} today", "no {p} this time",
               "there's no {p} on this one", "no {p} for this job", "no {p} whatsoever",
               "zero {p}", "no {p} at all today", "there's no {p} here", "no {p} for once")
UNDER_PRESSURE = ("the deadline is today", "the deadline is near", "the deadline is close",
                  "we are under time pressure", "we are in a hurry today", "this is a rush job",
                  "the time limit is strict", "the time limit is short", "we're under pressure",
                  "there is a deadline looming")
NO_DEADLINE_YET = ("the deadline is not today", "the deadline is next week",
                   "the deadline is weeks away", "the deadline is far off",
                   "the time limit is generous", "there is plenty of time", "we have all day",
                   "the deadline is next month", "the deadline was moved back")


# Written after test14 was read, from its misses, before test15 was read (new words occurring
# in test15 dropped). Slowing down for something fragile or a person asks for safety, whatever
# the slowness words say of speed ("slow down near the kid" was read as a speed request)
SLOW_NEAR = ("slow down near the {x}", "go slow around the {x}", "take it slow past the {x}",
             "ease up by the {x}",
             "creep past the {x}", "crawl past the {x}", "slowly past the {x}",
             "slow near the {x}")
CAREFUL_PACE = ("less speed, more care", "more care, less speed", "slower and safer",
                "care before pace", "slow and careful")
# a priority set aside for now ("cycle-time goals are paused") or praised as already good
# ("good effort on the timing", "safe and smooth, well done"): neither asks for it
SET_ASIDE = ("{n} goals are paused", "{n} is on hold", "{n} targets are suspended",
             "{n} can wait", "{n} is parked for now", "{n} comes later",
             "{n} is not today's concern")
PRAISED = ("good effort on {n}", "well done on {n}", "nice work on {n}", "great job with {n}",
           "{n} is already great", "{n} looks good already", "{n} is sorted",
           "{n} was fine last time")
# when, not what: a time frame names no priority ("next term" was read as a speed request)
TIME_FRAMES = ("next term", "next time", "from now on", "going forward", "tomorrow",
               "in future", "this week", "next run", "on the next attempt", "after lunch")
# a collision reported asks for its opposite; caution over a thing that takes a knock
# dismisses safety ("it spent the whole day tiptoeing around a pillow")
COLLIDED = ("it clipped the {obj}", "it knocked the {obj} over", "the arm hit the {obj} again",
            "it bumped the {person}", "it brushed the {obj}", "it ran into the {obj}",
            "the {obj} got knocked", "it struck the {obj} on the way")
# (no simile of fragility: "as if it were glass" labelled as dismissing safety taught the
# adapter that "cracks easily" does)
OVERCAUTIOUS = ("it tiptoes around the {robust}",
                "it spends a long time steering around the {robust}",
                "it's scared of the {robust}", "it creeps around the {robust}",
                "it dodges the {robust} every time", "it handles the {robust} like a bomb")
# following a surface asks for compliance ("match the contour of the panel as you press")
CONFORMS = ("match the contour of the {s}", "trace the contour of the {s}",
            "hug the surface of the {s}", "mould yourself to the {s}",
            "press along the {s} without forcing it", "let the tool ride over the {s}")
SURFACES = ("panel", "table top", "workpiece", "dome", "pipe", "car bonnet", "mould", "hull")
# a choice framed, not made ("if I had to pick between a gentle reach and a quick one")
CHOICES = ("if I had to pick between {a} and {b}", "choosing between {a} and {b}",
           "between {a} and {b}", "if it comes down to {a} or {b}")
OPTIONS = ("a gentle reach", "a quick one", "a fast reach", "a smooth one", "a careful reach",
           "a soft arrival", "a rapid one", "a cautious one")


def polarity_clauses(rng: np.random.Generator) -> list[dict]:
    """Clauses asking for or dismissing each priority in the polarity families above (an
    efficiency "thing" is a cost of time: avoiding it asks for speed)."""
    items = []
    for label, things in THINGS.items():
        for thing in things:
            for form in AVOIDS:
                items.append({"text": _fill(form.format(t=thing), rng), "label": f"{label}+"})
            if label != "efficiency" or thing in ("a slow reach", "a long cycle"):
                for form in ALLOWS:
                    t = thing.replace("{obj}", "{robust}") if label == "safety" else thing
                    items.append({"text": _fill(form.format(t=t), rng),
                                  "label": f"{label}-"})
    items += [{"text": _fill(f, rng), "label": "safety+"} for f in INTACT for _ in range(3)]
    items += [{"text": _fill(f"the arm should {y} {p}", rng), "label": "compliance+"}
              for y in YIELD for p in PUSHES if rng.random() < 0.5]
    items += [{"text": f"don't {v}", "label": "efficiency+"} for v in SLOWNESS for _ in range(3)]
    for form in SCENE:
        items += [{"text": form.format(x=x), "label": "safety+"}
                  for x in rng.choice(OBJECTS + PEOPLE, 6, replace=False)]
        items += [{"text": form.format(x=x), "label": "safety-"}
                  for x in rng.choice(ROBUST, 6, replace=False)]
    items += [{"text": t, "label": "safety-"} for t in NOTHING_THERE for _ in range(3)]
    items += [{"text": _fill(f.format(m=m), rng), "label": f"{label}+"}
              for label, more in MORE_OF.items() for m in more for f in ASK_MORE]
    items += [{"text": "calm it down", "label": "compliance+"}, {"text": "tone it down",
                                                                  "label": "compliance+"}]
    items += [{"text": _fill(f, rng), "label": "safety-"} for f in MADE_TO_HIT for _ in range(3)]
    for label, manners in MANNERS.items():
        for manner in manners:
            for frame in rng.choice(MANNER_FRAMES, 4, replace=False):
                verb = str(rng.choice(MANNER_VERBS))
                head, _, rest = verb.partition(" ")  # "the arm reaches the goal"
                text = frame.format(v=verb, vs=f"{head}s {rest}".strip(), m=manner)
                items.append({"text": _fill(text, rng), "label": label})
    for verb in HURRY:
        items += [{"text": f.format(v=verb), "label": "efficiency-"} for f in NO_HURRY]
        items += [{"text": f.format(v=verb), "label": "efficiency+"} for f in DO_HURRY]
    for label in QUALITIES:
        items += [{"text": _fill(f.format(q=q), rng), "label": label}
                  for q in QUALITIES[label]
                  for f in rng.choice(IMAGE_FRAMES if q.startswith("like ") else QUALITY_FRAMES,
                                      3, replace=False)]
        items += [{"text": _fill(f.format(q=q), rng), "label": label}
                  for q in COMPLAINTS[label]
                  for f in rng.choice(IMAGE_COMPLAINT_FRAMES if q.startswith("like ")
                                      else COMPLAINT_FRAMES, 3, replace=False)]
        items += [{"text": _fill(str(rng.choice(POLITE)).format(g=g), rng), "label": label}
                  for g in GERUNDS[label] for _ in range(2)]
    items += [{"text": _fill(f.replace("{cost}", str(rng.choice(COSTS))), rng),
               "label": "safety+"} for f in CONSEQUENCES for _ in range(2)]
    items += [{"text": _fill(f, rng), "label": "safety-"} for f in HARMLESS for _ in range(2)]
    items += [{"text": f, "label": "efficiency+"} for f in DEADLINES for _ in range(2)]
    items += [{"text": f.format(p=p), "label": "efficiency-"} for f in NO_PRESSURE
              for p in PRESSURES]
    items += [{"text": f, "label": "efficiency+"} for f in UNDER_PRESSURE for _ in range(3)]
    items += [{"text": f, "label": "efficiency-"} for f in NO_DEADLINE_YET for _ in range(3)]
    items += [{"text": f.format(x=x), "label": "safety+"} for f in SLOW_NEAR
              for x in rng.choice(OBJECTS + PEOPLE, 6, replace=False)]
    items += [{"text": f, "label": "safety+"} for f in CAREFUL_PACE for _ in range(3)]
    for label in PRIORITIES:
        items += [{"text": f.format(n=n), "label": f"{label}-"} for f in SET_ASIDE + PRAISED
                  for n in rng.choice(NOUN[label], 2, replace=False)]
    items += [{"text": f, "label": "neutral"} for f in TIME_FRAMES for _ in range(3)]
    items += [{"text": _fill(f, rng), "label": "safety+"} for f in COLLIDED for _ in range(3)]
    items += [{"text": _fill(f, rng), "label": "safety-"} for f in OVERCAUTIOUS for _ in range(3)]
    items += [{"text": f.format(s=x), "label": "compliance+"} for f in CONFORMS
              for x in rng.choice(SURFACES, 3, replace=False)]
    items += [{"text": f.format(a=a, b=b), "label": "neutral"} for f in CHOICES
              for a, b in [rng.choice(OPTIONS, 2, replace=False) for _ in range(3)]]
    return items


def written_clauses() -> list[dict]:
    """The hand-written clauses (``clauses.jsonl``): people's phrasings of asking for or
    dismissing a priority (a payload that must not spill, a foam obstacle, "we can lose a few
    seconds"), and neutral ones (greetings, the task itself)."""
    return load(WRITTEN_CLAUSES)


def clause_corpus(seed: int = 0, copies: int = 4) -> list[dict]:
    """Short clauses labelled with what they say of one priority: ``<label>+`` (asks for it),
    ``<label>-`` (dismisses it) or ``neutral``, generated and hand-written (each of those
    ``copies`` times); the reader's first stage learns these."""
    rng = np.random.default_rng(seed)
    items = [dict(c) for c in written_clauses() for _ in range(copies)]
    for label in PRIORITIES:
        for phrase in EMPHASIS[label]:
            items += [{"text": _fill(phrase, rng), "label": f"{label}+"} for _ in range(copies)]
        for phrase in DISMISSAL[label]:
            items += [{"text": _fill(phrase, rng), "label": f"{label}-"}
                      for _ in range(copies + 2)]
        for noun in NOUN[label]:
            items += [{"text": t.format(n=noun), "label": f"{label}+"} for t in ASKS]
            items += [{"text": t.format(n=noun), "label": f"{label}-"} for t in DISMISSES]
    for phrase in (*FILLER, *BALANCED, *TASK_ONLY):
        if phrase:
            items += [{"text": phrase, "label": "neutral"} for _ in range(copies)]
    for b in PRIORITIES:  # "b matters more than a": b asked for, whatever a is
        for a in PRIORITIES:
            if a != b:
                items += [{"text": _sentence(str(rng.choice(ORDERING)).format(
                    a=rng.choice(NOUN[a]), b=rng.choice(NOUN[b]))), "label": f"{b}+"}
                    for _ in range(copies)]
    return items + polarity_clauses(rng)
