"""The clauses of a task description and how much each one counts (its discourse weight).

People rank their wishes with a handful of words: "X would be nice, **but** Y" (the clause after
a contrast outranks the one before), "go fast. **Actually, scratch that**: ..." (a correction
withdraws what came before), "**above all** ..." (emphasis), "if you can ...", "... would be
great" (a concession: a wish granted, not insisted on), "**even if** it is slower, ..." (a
conceded condition), "... **as long as** ..." (the condition is the constraint). The reader
(``llm/reader.py``) reads each clause's priority with its classifier and sums the readings
with these weights, so the ranking is decided by the sentence's structure, not by which words
it happens to share with the training corpus. Every weight comes with the markers that set it
(``avmc advise --explain`` prints them).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

__all__ = ["MARKERS", "NEGATABLE", "POLARITY_CUES", "WEIGHTS", "Clause", "clauses", "polarity_cues",
           "weigh"]

# conjunctions and discourse words that start a clause, by what they do to the ranking
MARKERS: dict[str, tuple[str, ...]] = {
    "contrast": ("but", "however", "yet", "still", "that said", "having said that",
                 "nevertheless", "nonetheless", "then again", "on the other hand", "except",
                 "though"),
    "correction": ("no", "nope", "hmm", "actually", "on second thought", "on second thoughts",
                   "scratch that", "forget that", "forget what i said", "never mind", "no wait",
                   "wait", "correction", "i mean", "rather", "instead", "hmm no", "no no",
                   "strike that", "let me rephrase", "change of plan", "change of plans"),
    # a conceded clause when it opens its sentence ("Although it is slower, ..."); after a
    # main clause "although" and "even though" add a reservation that outranks it, "while"
    # is mostly temporal, and "even if" concedes wherever it stands
    "concessive": ("although", "even though", "even if", "while", "whilst", "granted",
                   "whereas", "no matter how", "no matter what"),
    "condition": ("as long as", "so long as", "provided that", "provided", "only if",
                  "on condition that"),
}
# inside a clause: a wish granted but not insisted on, or a wish put first
HEDGES = ("would be nice", "would be great", "would be good", "would be ideal",
          "would help", "nice to have", "a bonus", "is a plus", "if you can",
          "if possible", "if it's possible", "if it is possible", "where possible",
          "ideally", "doesn't hurt", "does not hurt", "is welcome", "i don't mind",
          "i do not mind", "if time allows", "it'd be nice", "helps", "not a must",
          "not essential", "optional", "if convenient", "for what it's worth", "preferably",
          "if you like", "if you want", "bonus points", "no big deal if not",
          "counts for something", "i suppose", "i know", "usually", "normally",
          "typically", "of course", "in general", "if it must", "if you must", "if need be",
          "if necessary", "if needed", "so be it", "is nice", "are nice")
# hedges only when they stand as their own clause ("Sure, ...", but "make sure" is no hedge)
LEADING_HEDGES = ("sure", "granted", "fair enough", "okay fine", "of course", "could",
                  "could have", "nice to have")
# a heading that dismisses what follows ("WON'T: chase cycle time", MoSCoW lists)
LEADING_DISMISSALS = ("won't", "wont", "won't have", "will not")
EMPHASES = ("above all", "most important", "main thing", "main concern", "the priority",
            "top priority", "first priority", "what counts", "what really counts",
            "what matters", "first and foremost", "more important", "matters more",
            "crucial", "whatever you do", "whatever happens", "key thing", "first thing",
            "the point is", "number one", "critical", "non-negotiable", "must", "essential",
            "the real concern", "my concern", "the real point", "real issue", "real goal",
            "the point is", "what i need", "what i really need",
            "what i want", "all that matters", "only thing", "priority is", "mainly",
            "mostly", "most of all", "primarily", "more than anything", "counts for more",
            "counts more", "first of all", "under any circumstances", "at all costs",
            "at any cost", "is nicer", "are nicer", "is better", "are better", "is preferable")
# emphases only as a heading of their own ("priority: throughput")
LEADING_EMPHASES = ("priority", "objective", "focus", "main goal")
# a bare answer to a question clause ("Glass intact? Must be."): it emphasises the question
AFFIRMATIONS = ("must be", "absolutely", "definitely", "essential", "critical", "a must",
                "non-negotiable", "mandatory", "yes please", "top priority", "crucial", "yes")
WEIGHTS = {"contrast": 2.0, "before_contrast": 0.5, "withdrawn": 0.1, "emphasis": 2.0,
           "hedge": 0.3, "concessive": 0.3, "condition": 2.0,
           "outranked": 0.2, "accepted": 0.3, "avoided": 2.0}

_LEADS = sorted((w for words in MARKERS.values() for w in words), key=len, reverse=True)
_LEAD_KIND = {w: kind for kind, words in MARKERS.items() for w in words}
# separators: sentence ends, commas, dashes, and (after a space) the conjunctions that join
# clauses, where a word follows ("thanks ever so." is one clause); "so" and "unless" split
# without a ranking role
_CONJUNCTIONS = ("but", "however", "yet", "although", "even though", "even if",
                 "whereas", "while", "whilst", "as long as", "so long as", "provided that",
                 "unless", "so", "except")
_SEPARATOR = re.compile(
    r"(?P<enum>(?<![^\s:;,])\(?[1-9][.)](?=\s))|(?P<punct>\.{2,}|[;!?:()\n]+|[.,](?!\d)|(?<!\d)[.,]|\s[-–—]+\s|[–—]|\s#+\s)|\s+(?P<conj>"
    + "|".join(re.escape(c) for c in sorted(_CONJUNCTIONS, key=len, reverse=True))
    + r")\b(?=\s+\w|\s*,)",
    re.IGNORECASE)
_WORDS = re.compile(r"[a-z']+")


@dataclass
class Clause:
    """One clause, the markers that weigh it, and its weight (1 = plain)."""

    text: str
    markers: list[str] = field(default_factory=list)
    weight: float = 1.0
    opens_sentence: bool = True
    dismisses_previous: bool = False  # a bare verdict ("Irrelevant.") on the clause before
    rank: int | None = None  # its place in an enumerated list ("1) ... 2) ...")
    # a cost granted ("even at the cost of cycle time", "whether it takes one second or ten")
    # or a heading that dismisses ("WON'T: chase cycle time"): what it names is dismissed,
    # whatever its words ask for
    accepts_cost: bool = False
    # an alternative turned down ("a pit stop, not a Sunday drive"; "fast beats smooth"): read
    # without its "not", the opposite of what it names is asked
    rejected: bool = False


_FILLERS = {"please", "really", "just", "and", "then", "also", "oh", "well", "ok",
            "okay", "so", "but", "of", "all", "though", "i", "think", "guess"}
# these lead a clause only alone or before a comma ("no, ..." but not "no contact")
_COMMA_ONLY = ("no", "nope", "hmm", "wait", "still", "rather", "instead")


def _lead(text: str) -> tuple[str | None, str]:
    """(the discourse word a clause starts with, the clause without it)."""
    low = text.lower()
    for word in _LEADS:
        if low == word or low.startswith(word + ",") or (
                low.startswith(word + " ") and word not in _COMMA_ONLY):
            return word, text[len(word):].strip(" ,")
    return None, text


def _standalone(piece: str) -> str | None:
    """A hedge, emphasis or dismissal standing as its own clause ("if you can,", "above all,",
    "WON'T:"): it weighs the next clause."""
    words = _WORDS.findall(piece.lower())
    for tag, phrases in (("hedge", HEDGES + LEADING_HEDGES),
                         ("emphasis", EMPHASES + LEADING_EMPHASES),
                         ("dismissal", LEADING_DISMISSALS)):
        phrase = _contains(piece, phrases)
        if phrase is not None and set(words) - set(_WORDS.findall(phrase)) <= _FILLERS:
            return f"{tag}: {phrase}"
    return None


# a clause that is only a verdict on the one before ("Cycle time? Irrelevant."): it dismisses it
VERDICTS = ("irrelevant", "doesn't matter", "does not matter", "not important", "who cares",
            "no matter", "not a concern", "no concern", "unimportant", "not an issue",
            "don't care", "not needed", "not relevant", "secondary", "meh", "whatever",
            "whatever it takes", "as long as it takes", "no matter how long", "flexible",
            "not important", "optional", "who cares", "no")
# words that tell a clause's polarity whatever its topic: the clause stage sees which occur
# (llm/reader.py), so "acceptable" or "no need" dismisses speed as it dismisses contact
POLARITY_CUES = ("fine", "okay", "ok", "acceptable", "allowed", "no problem", "no harm",
                 "harmless", "doesn't matter", "does not matter", "don't worry", "no need",
                 "irrelevant", "not critical", "not important", "secondary", "no concern",
                 "ignore", "forget", "don't care", "can take", "won't hurt", "no big deal",
                 "not the point", "not required", "not needed", "not a concern", "nobody",
                 "no", "not", "never", "don't", "avoid", "without", "must", "careful",
                 "keep", "stay", "please", "minimise", "as possible", "break", "damage",
                 "fragile", "easily", "would", "too", "more", "less", "only", "slow",
                 "slowly", "unhurried", "take your time",
                 # asking without a negation ("smooth is mandatory", "damping is everything")
                 "mandatory", "required", "essential", "everything", "crucial", "vital",
                 "matters", "important", "key", "priority", "need", "needs", "necessary",
                 "care", "want", "insist", "have to", "has to",
                 # granting a cost ("we can lose a few seconds", "it can wait")
                 "can lose", "can wait", "can afford", "can spare", "can be", "may",
                 "unimportant", "unnecessary", "least",
                 # a cost denied ("rubbing against it costs nothing")
                 "costs nothing", "cost nothing", "no cost")
# words whose polarity a negation before them turns ("not fine to wobble" asks, "fine" grants;
# "cannot lose the lens" asks, "can lose a few seconds" grants): the clause stage sees each
# of these negated as a cue of its own
NEGATABLE = ("fine", "okay", "ok", "acceptable", "allowed", "problem", "harmless", "matter",
             "matters", "important", "required", "needed", "necessary", "care", "worry",
             "hurry", "rush", "mind", "want", "lose", "afford", "good", "need", "have",
             "flatten", "touch", "break", "dent", "scratch", "bump", "hit")
_NEGATIONS = ("not", "no", "never", "isn't", "aren't", "wasn't", "don't", "doesn't", "hardly",
              "nothing", "cannot", "can't", "won't", "mustn't", "shouldn't", "without")


def _words(text: str) -> list[str]:
    return _WORDS.findall(text.lower().replace("’", "'"))


def _negated_at(words: list[str], i: int) -> bool:
    """Whether a negation stands among the three words before ``words[i]``."""
    return any(w in _NEGATIONS for w in words[max(0, i - 3):i])


def polarity_cues(text: str) -> list[float]:
    """Which of ``POLARITY_CUES`` occur in ``text`` (as whole words), then which of
    ``NEGATABLE`` occur negated (1.0 or 0.0 each)."""
    words = _words(text)
    low = " " + " ".join(words) + " "
    negated = {w for i, w in enumerate(words) if _negated_at(words, i)}
    return ([float(" " + " ".join(_WORDS.findall(c)) + " " in low) for c in POLARITY_CUES]
            + [float(w in negated) for w in NEGATABLE])


def _contains(text: str, phrases: tuple[str, ...]) -> str | None:
    """The first of ``phrases`` in ``text`` (as whole words) that no negation precedes within
    three words ("not critical" is no emphasis)."""
    words = _words(text)
    low = " " + " ".join(words) + " "
    for phrase in phrases:
        at = low.find(" " + " ".join(_WORDS.findall(phrase)) + " ")
        if at >= 0 and not _negated_at(words, len(low[:at].split())):
            return phrase
    return None


# a question about what matters ("Q: what matters most in this run?"): its answer is the
# priority, the question itself names none
_PRIORITY_QUESTION = re.compile(r"^(?:so\s+|and\s+)?(?:what|which)\b.*\b(?:matters?|important|"
                                r"priority|priorities|counts?|care\s+about|focus)\b", re.IGNORECASE)
_ENUM = re.compile(r"(?<![^\s:;,])\(?[1-9][.)](?=\s)")
# "however long it takes", "however slow that makes you": "however" before a degree word
# concedes (no matter how), it does not contrast
_HOW_WORDS = ("long", "slow", "slowly", "much", "many", "hard", "fast", "quickly", "late",
              "little", "far", "tedious", "boring", "awkward", "ugly")
# "I'd rather (sooner) be late than break the vial": what one would rather do is an accepted
# cost, what comes after "than" is what must not happen (plain "X rather than Y" puts X above
# Y; "Rather than X, Y" and "Instead of X, Y" turn X down)
_WOULD_RATHER = re.compile(r"\b(?:would|'d|’d|had)\s+(?:\w+\s+)?(?:rather|sooner)\b",
                           re.IGNORECASE)
_THAN = re.compile(r"\b(?:matters?|counts?|important|care|prefer\w*|rather|sooner|better|"
                   r"more to me)\b"
                   r"[^,;]*?\s(than)\s", re.IGNORECASE)


_ORDINALS = {"first": 1, "firstly": 1, "second": 2, "secondly": 2, "third": 3, "thirdly": 3,
             "fourth": 4}
_AFTER = ("then", "next", "last", "lastly", "finally")  # the place after the one before
_RANKING = re.compile(r"\b(?:order|priorit\w*|rank\w*|importance|first)\b", re.IGNORECASE)


def _ordinal_ranks(pieces: list) -> list:
    """Ranks from ordinal words, where at least two pieces carry one: "people first, parts
    second, cycle time last", "priorities: the child's hand, then accuracy, then time" (the
    piece before the first "then" is first; a "then" ranks only in a text that speaks of an
    order or says "first": "go fast, then settle softly" is a sequence of moves)."""
    ranking = _RANKING.search(" ".join(p[1] for p in pieces)) is not None
    ranks: list[int | None] = [None] * len(pieces)
    current = 0
    for i, (_, piece, *_rest) in enumerate(pieces):
        words = _WORDS.findall(piece.lower())
        if not words:
            continue
        place = _ORDINALS.get(words[0]) or _ORDINALS.get(words[-1])
        if place is None and (words[0] in _AFTER and ranking or words[-1] == "last"):
            if current == 0 and i > 0 and ranks[i - 1] is None:
                before = _WORDS.findall(pieces[i - 1][1].lower())
                if not before or before[0] in ("if", "when", "once", "until", "unless"):
                    continue
                ranks[i - 1] = current = 1
            place = current + 1 if current else None
        if place is not None:
            ranks[i] = current = place
    if sum(r is not None for r in ranks) < 2:
        return pieces
    return [(c, p, o, a, r if r is not None else rank)
            for (c, p, o, a, rank), r in zip(pieces, ranks, strict=True)]


def _bare(piece: str, phrases: tuple[str, ...]) -> str | None:
    """The phrase ``piece`` is, fillers apart ("Irrelevant.", "must be"), or None."""
    words = set(_WORDS.findall(piece.lower()))
    phrase = _contains(piece, tuple(sorted(phrases, key=len, reverse=True)))
    if phrase is None or words - set(_WORDS.findall(phrase)) - {"is", "it", "that"} - _FILLERS:
        return None
    return phrase


_NOT_MORE = re.compile(r"\b(?:not|never|\w+n[’']t)\b[^,;]*\b(?:matters?|counts?|important)\b",
                       re.IGNORECASE)


# "X, not a Y": Y is the alternative turned down (a determiner after "not": "fast, not hitting
# anything" asks for safety and is read as it stands)
_NOT_ALTERNATIVE = re.compile(r"^not\s+(?=(?:a|an|the|our|your|my|their|his|her|some|any|this|"
                              r"that)\s)", re.IGNORECASE)
# "Rather than racing, creep past it", "Instead of X, Y": X is turned down
_RATHER_THAN = re.compile(r"^\s*(?:rather\s+than|instead\s+of)\s+(?=\w)", re.IGNORECASE)
# "fast beats smooth", "people trump parts": what comes after is turned down
_BEATS = re.compile(r"\s(beats|trumps?|outranks?|wins over)\s|\s*(>>?|≫)\s*", re.IGNORECASE)


def _than(piece: str) -> tuple[str, str | None]:
    """"A gentle arrival matters more than a fast one": (what is put first, what it is put
    above), or (piece, None)."""
    m = _THAN.search(piece)
    if m is None or re.search(r"\b(?:no more|less|at most|not more)\s+than\b", piece, re.I):
        return piece, None
    head, tail = piece[: m.start(1)].strip(), piece[m.end(1):].strip()
    return (head, tail) if len(tail) > 2 else (piece, None)


# a clause that grants a cost: "(even) at the cost of X", "at the expense of X", "whether it
# takes one second or ten", "even if it costs X", "we can spare / lose / afford X"
_COST = re.compile(r"^(?:even\s+)?(?:at\s+the\s+(?:cost|expense)\s+of|if\s+it\s+costs|"
                   r"even\s+if\s+it\s+costs|whether\s+(?:it|that|this)\s+takes|"
                   r"(?:we|you|i|they)\s+(?:can|could)\s+(?:easily\s+)?(?:spare|lose|afford|"
                   r"sacrifice|give\s+up))\b", re.IGNORECASE)
# "reach slowly if that's what it takes to leave the glass standing": the first part is the
# cost granted, the purpose after it is what is asked
_WHAT_IT_TAKES = re.compile(r"\s*,?\s+if\s+(?:that's|that\s+is|that’s|it's|it\s+is|it’s)\s+"
                            r"what\s+it\s+takes\b\s*(?:to\s+)?", re.IGNORECASE)
# "nothing near the target but a pile of rags": this "but" is "except", not a contrast
_NOTHING_BUT = re.compile(r"^\s*(?:(?:there(?:'s|’s|\s+is)|there\s+are)\s+)?(?:nothing|nobody|"
                          r"no\s+one|none)\b[^,;:]*$", re.IGNORECASE)
# a piece that is only a negation ("Do not, under any circumstances, crush it"): it negates
# the next piece
_BARE_NEGATION = {"do", "not", "don't", "dont", "never", "please", "no", "you", "must", "should",
                  "mustn't", "shouldn't", "can't", "cannot"}
# a pronoun that names the scene's thing after a verb of contact or room ("a guide dog lies by
# the bench. Give it plenty of room"; "do not swing into it"): read with its antecedent
_PRONOUN = re.compile(
    r"\b(?P<verb>give|into|against|hit|bump|touch|knock|poke|crack|break|scratch|dent|crush|"
    r"squash|tip|spare|avoid|protect|mind|leave|around|near|past|from|of|on|off|brush|graze|"
    r"nudge|disturb|wake|startle|upset|topple|tap|jostle|scrape|clip|swipe)\s+(?P<pronoun>it|them)"
    r"\b(?!\s*(?:is|was|takes|'s|’s))", re.IGNORECASE)
_CARE = {"give", "spare", "avoid", "protect", "mind", "leave", "around", "past", "from"}
_ANTECEDENT = re.compile(
    r"\b(?:the|a|an|my|our|your|his|her|their|this|that|some)\s+(?P<np>(?:[\w'’-]+\s+){0,3}?"
    r"[\w'’-]+?)(?=\s+(?:is|are|was|were|sits?|sitting|lies|lying|stands?|standing|of|next|"
    r"by|beside|near|on|in|at|right|has|have|looks|just|still)\b|\s*$)", re.IGNORECASE)
_NOT_ANTECEDENT = {"target", "goal", "arm", "robot", "bench", "table", "cell", "reach", "way",
                   "end", "time", "motion", "move", "approach", "task", "run", "desk", "floor",
                   "side", "left", "right", "front", "back", "corner", "shelf", "wall"}


def _antecedent(text: str) -> str | None:
    """The first thing a clause names with a determiner ("a guide dog is lying by the bench":
    "guide dog"), places and the task's own nouns apart."""
    for m in _ANTECEDENT.finditer(text):
        words = _words(m["np"])
        if words and words[-1] not in _NOT_ANTECEDENT:
            return m["np"].strip()
    return None


def _resolve_pronouns(parts: list[Clause]) -> list[Clause]:
    """Replace "it"/"them" after a verb of contact or room by the thing the clause before
    named, so the clause is read with what it is about (the marker says so)."""
    for i in range(1, len(parts)):
        m = _PRONOUN.search(parts[i].text)
        words = _words(parts[i].text)
        # only where the clause keeps away from it ("do not swing into it", "give it room");
        # "knock it aside" says what the thing is not, and is read as it stands
        if m is None or not (set(words) & set(_NEGATIONS) or m["verb"].lower() in _CARE):
            continue
        for earlier in reversed(parts[max(0, i - 2):i]):
            thing = _antecedent(earlier.text)
            if thing is not None:
                parts[i].text = (parts[i].text[: m.start("pronoun")] + f"the {thing}"
                                 + parts[i].text[m.end("pronoun"):])
                parts[i].markers.append(f"{m['pronoun']}: the {thing}")
                break
    return parts


# a rating at the end of a clause or standing after it ("care 80%", "Urgency: 1/10", "speed:
# 2/5 important"): the clause weighs 2 x its share (80 % -> 1.6, 1/10 -> 0.2)
_RATING = re.compile(r"(?:^|\s)(?P<a>\d+(?:[.,]\d+)?)\s*(?:%|percent\b|/\s*(?P<b>\d+)|"
                     r"out\s+of\s+(?P<c>\d+))\s*(?:important|importance|priority)?\s*$",
                     re.IGNORECASE)


def _rating(piece: str) -> tuple[str, float] | None:
    """(the piece without its rating, the rating as a share in [0, 1]), or None."""
    m = _RATING.search(piece)
    if m is None or len(_words(piece[: m.start()])) > 4:
        return None
    whole = float(m["b"] or m["c"] or 100.0)
    return piece[: m.start()].strip(" :=-"), min(max(float(m["a"].replace(",", ".")) / whole
                                                      if whole else 0.0, 0.0), 1.0)


def _pieces(text: str) -> list[tuple[str | None, str, bool, bool, int | None]]:
    """``text`` cut at its separators: (the conjunction that split the piece off, the piece,
    whether it opens a sentence, whether the piece before was a question, its list rank)."""
    pieces: list[tuple[str | None, str, bool, bool, int | None]] = []
    start, conj, opens, asked, rank = 0, None, True, False, None
    enumerated = len(_ENUM.findall(text)) >= 2  # "1) ... 2) ...": a ranked list
    for m in _SEPARATOR.finditer(text):
        if m["enum"] and not enumerated:
            continue
        if (m["conj"] and m["conj"].lower() == "but"
                and _NOTHING_BUT.match(text[start : m.start()])):
            continue  # "nothing near it but rags": except
        pieces.append((conj, text[start : m.start()], opens, asked, rank))
        conj = m["conj"].lower() if m["conj"] else None
        opens = bool(m["enum"]) or bool(m["punct"]) and bool(re.search(r"[.;!?\n]", m["punct"]))
        asked = bool(m["punct"]) and "?" in m["punct"]  # the piece before was a question
        rank = int(re.sub(r"\D", "", m["enum"])) if m["enum"] else (rank if not opens else None)
        start = m.end()
    pieces.append((conj, text[start:], opens, asked, rank))
    return pieces if enumerated else _ordinal_ranks(pieces)


def _split(piece: str, markers: list[str], opens: bool, rank: int | None, bare: bool,
           follows: bool) -> list[Clause]:
    """One piece as its clauses: "X if that's what it takes to Y", "X, not a Y" (``follows``:
    a clause came before), "X beats Y", "X matters more than Y", "I'd rather X than Y", or the
    piece itself (a cost granted is marked)."""
    if (takes := _WHAT_IT_TAKES.search(piece)) is not None and takes.start() > 2:
        rest = piece[takes.end():]
        return [Clause(piece[: takes.start()], [*markers, "cost: what it takes"],
                       opens_sentence=opens, rank=rank, accepts_cost=True),
                *([Clause(rest, ["purpose: what it takes"], opens_sentence=False, rank=rank)]
                  if len(rest) > 2 else [])]
    if follows and not opens and not markers and (alt := _NOT_ALTERNATIVE.match(piece)):
        return [Clause(piece[alt.end():], ["not: an alternative turned down"],
                       opens_sentence=False, rank=rank, rejected=True)]
    if (turned_down := _RATHER_THAN.match(piece)) is not None:
        alternative, _, rest = piece[turned_down.end():].partition(",")
        return [Clause(alternative, [*markers, "rather than: turned down"], opens_sentence=opens,
                       rank=rank, rejected=True),
                *([Clause(rest.strip(), [], opens_sentence=False, rank=rank)]
                  if rest.strip() else [])]
    if (beats := _BEATS.search(piece)) is not None and beats.start() > 1:
        verb = (beats[1] or beats[2]).lower()
        return [Clause(piece[: beats.start()], [*markers, f"{verb}: put first"],
                       opens_sentence=opens, rank=rank),
                Clause(piece[beats.end():], [f"{verb}: turned down"],
                       opens_sentence=False, rank=rank, rejected=True)]
    head, tail = _than(piece)
    rather = bool(tail) and _WOULD_RATHER.search(head) is not None
    cost = _COST.match(head) is not None
    # "X doesn't matter more than Y": Y is put first
    turned = bool(tail) and not rather and _NOT_MORE.search(head) is not None
    parts = [Clause(head, [*markers, *(["rather: accepted"] if rather else []),
                           *(["cost: granted"] if cost else []),
                           *(["than: outranked"] if turned else [])],
                    opens_sentence=opens, dismisses_previous=bare, rank=rank, accepts_cost=cost)]
    if tail:
        parts.append(Clause(tail, ["than: put first" if turned else
                                   "than: avoided" if rather else "than: outranked"],
                            opens_sentence=False, rank=rank))
    return parts


# a run of four or more one-word sentences is one sentence said emphatically ("Cat. On. The.
# Bench.")
_DOTTED = re.compile(r"(?<![\w.])(?:[\w']+\.\s+){3,}[\w']+(?=\.|$)")


def clauses(text: str) -> list[Clause]:
    """The clauses of ``text`` (at least one), each with the discourse words that lead it
    (a conjunction that split it off, or a word it starts with) still unweighted."""
    text = _DOTTED.sub(lambda m: re.sub(r"\.\s+", " ", m[0]), text)
    out: list[Clause] = []
    pending: list[str] = []  # markers standing alone ("Actually," "But:") lead the next clause
    negation = ""  # a piece that is only a negation ("Do not,") leads the next piece
    sentence_start = True
    for conj, piece, opens, asked, rank in _pieces(text):
        sentence_start = sentence_start or opens
        piece = piece.strip(" \"'")
        piece_words = set(_words(piece))
        if piece_words and piece_words <= _BARE_NEGATION and piece_words & {
                "not", "don't", "dont", "never", "mustn't", "shouldn't", "can't", "cannot"}:
            negation = f"{negation} {piece}".strip()
            continue
        if negation and _standalone(piece) is None:
            piece, negation = f"{negation} {piece}", ""
        markers = [*pending, *([conj] if conj else [])]
        while True:
            word, rest = _lead(piece)
            if word is None:
                break
            markers.append(word)
            piece = rest
        if (rated := _rating(piece)) is not None:
            piece = rated[0]
            if not _words(piece) and out:  # "Urgency: 1/10": the rating of the clause before
                out[-1].markers.append(f"rating: {rated[1]:.2f}")
                continue
            markers.append(f"rating: {rated[1]:.2f}")
        if len(piece) <= 2 or set(_WORDS.findall(piece.lower())) <= _FILLERS:
            pending = markers  # nothing to read ("sure", "ok"): its markers lead the next
            continue
        if asked and out and _PRIORITY_QUESTION.match(out[-1].text):
            out.pop()  # "What matters most? Not scratching the mould.": the answer says it
            markers.append("emphasis: the answer to what matters")
        if asked and out and (yes := _bare(piece, AFFIRMATIONS)) is not None:
            out[-1].markers.append(f"emphasis: {yes}")  # "Glass intact? Must be."
            continue
        if (alone := _standalone(piece)) is not None:
            pending = [*markers, alone]
            continue
        if markers and markers[-1] == "however" and piece.lower().startswith(_HOW_WORDS):
            markers[-1] = "even if"  # "however long it takes": conceded wherever it stands
        if piece.lower().endswith((" though", " however")):
            markers.append("though")  # "careful with the vase, though": this clause outranks
        pending = []
        words = _WORDS.findall(piece.lower())
        if (out and not sentence_start and not markers and rank is None and len(words) <= 2
                and _contains(piece, VERDICTS) is None and not out[-1].rejected):
            out[-1].text = f"{out[-1].text}, {piece}"  # "a smooth, soft arrival": one clause
            continue
        bare = bool(out) and _bare(piece, VERDICTS) is not None and (
            asked or _bare(piece, VERDICTS) != "no")
        new = _split(piece, markers, sentence_start, rank, bare, bool(out))
        if any(m.startswith("dismissal: ") for m in markers):  # "WON'T: chase cycle time"
            for part in new:
                part.accepts_cost = True
        out += new
        sentence_start = False
    return _resolve_pronouns(out) or [Clause(text.strip())]


def weigh(parts: list[Clause]) -> list[Clause]:
    """Set each clause's weight from its markers (``WEIGHTS``), earliest first: a contrast
    halves what came before and doubles its own clause, a correction withdraws what came
    before, a hedge or a concessive clause counts less, emphasis and a condition more."""
    for i, part in enumerate(parts):
        kinds = [_LEAD_KIND.get(m) for m in part.markers]
        notes = []
        if "correction" in kinds:
            for earlier in parts[:i]:
                earlier.weight *= WEIGHTS["withdrawn"]
            notes.append("corrects what came before")
        elif "contrast" in kinds:
            for earlier in parts[:i]:
                earlier.weight *= WEIGHTS["before_contrast"]
            part.weight *= WEIGHTS["contrast"]
            notes.append("contrast: outranks what came before")
        concessive = [m for m, k in zip(part.markers, kinds, strict=True) if k == "concessive"]
        if concessive and (part.opens_sentence or "even if" in concessive
                           or "granted" in concessive):
            part.weight *= WEIGHTS["concessive"]
            notes.append("conceded")
        elif concessive and i > 0 and set(concessive) & {"although", "even though", "whereas"}:
            for earlier in parts[:i]:
                earlier.weight *= WEIGHTS["before_contrast"]
            part.weight *= WEIGHTS["contrast"]
            notes.append("a reservation: outranks what came before")
        if "condition" in kinds:
            part.weight *= WEIGHTS["condition"]
            notes.append("a condition: the constraint")
        if part.rank is not None:
            part.weight *= 2.0 / part.rank
            notes.append(f"item {part.rank} of a ranked list")
        for m in part.markers:
            if m.startswith("rating: "):
                part.weight *= 2.0 * float(m.removeprefix("rating: "))
                notes.append(f"rated {m.removeprefix('rating: ')}")
        if "than: outranked" in part.markers:
            part.weight *= WEIGHTS["outranked"]
        if "rather: accepted" in part.markers:
            part.weight *= WEIGHTS["accepted"]
        if "than: avoided" in part.markers or "purpose: what it takes" in part.markers:
            part.weight *= WEIGHTS["avoided"]
        hedge, emphasis = _contains(part.text, HEDGES), _contains(part.text, EMPHASES)
        for m in part.markers:
            tag, _, phrase = m.partition(": ")
            hedge, emphasis = (phrase, None) if tag == "hedge" else (
                (None, phrase) if tag == "emphasis" else (hedge, emphasis))
        if hedge and emphasis and emphasis in hedge:  # "if it must": a hedge
            emphasis = None
        if hedge and not emphasis:
            part.weight *= WEIGHTS["hedge"]
            notes.append(f"hedged ({hedge!r})")
        elif emphasis and not hedge:
            part.weight *= WEIGHTS["emphasis"]
            notes.append(f"emphasis ({emphasis!r})")
        if part.dismisses_previous:
            notes.append("a verdict: dismisses the clause before")
        part.markers = [*part.markers, *notes] if notes else part.markers
    return parts
