"""How a task text reaches the Guidance: discourse weights, numbers with units, --explain."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from avmc.cli import main
from avmc.llm.advisors import OfflineAdvisor, build_messages
from avmc.llm.discourse import WEIGHTS, clauses, weigh
from avmc.llm.quantities import stated_thresholds, strictest, threshold_scores
from avmc.llm.reader import load_reader
from tests.reader_splits import load_split

LIMITS = {"stiffness_n_per_m": (20.0, 1500.0), "damping_n_s_per_m": (2.0, 120.0)}


def weights_of(text: str) -> list[tuple[str, float]]:
    return [(c.text, c.weight) for c in weigh(clauses(text))]


# ----------------------------------------------------------------------------- discourse
def test_a_contrast_outranks_a_hedged_wish():
    (first, w1), (second, w2) = weights_of("Speed would be nice, but the vase must stay whole.")
    assert first == "Speed would be nice" and second == "the vase must stay whole"
    assert w1 == pytest.approx(WEIGHTS["hedge"] * WEIGHTS["before_contrast"])
    assert w2 == pytest.approx(WEIGHTS["contrast"] * WEIGHTS["emphasis"])


def test_a_correction_withdraws_what_came_before():
    parts = weights_of("Go fast. Actually, scratch that: keep away from the lamp.")
    assert parts == [("Go fast", WEIGHTS["withdrawn"]), ("keep away from the lamp", 1.0)]


def test_a_conceded_clause_and_a_condition():
    assert weights_of("Even if it is slower, keep clear of the glass.") == [
        ("it is slower", WEIGHTS["concessive"]), ("keep clear of the glass", 1.0)]
    parts = weights_of("I don't mind a longer reach, as long as nothing wobbles.")
    assert parts[0][1] < 1.0 < parts[1][1]


def test_a_ranked_list_weighs_its_items_by_rank():
    parts = weights_of("Priorities: 1) no contact with the vase 2) accuracy 3) speed.")
    ranked = [w for text, w in parts if text != "Priorities"]
    assert ranked == sorted(ranked, reverse=True) and len(ranked) == 3


def test_ordinal_words_rank_a_list_and_a_sequence_of_moves_is_no_list():
    parts = weigh(clauses("The rule is simple: people first, parts second, cycle time last."))
    assert [(c.text, c.rank) for c in parts][1:] == [
        ("people first", 1), ("parts second", 2), ("cycle time last", 3)]
    chain = weigh(clauses("Priorities, in order: the child's hand, then accuracy, then time."))
    assert [c.rank for c in chain] == [None, 1, 2, 3]
    assert chain[1].weight > chain[2].weight > chain[3].weight
    # "then" in a text that speaks of no order, and after "if", is a sequence, not a ranking
    for text in ("Go fast, then settle softly.", "If it rings, then damp it more."):
        assert all(c.rank is None and c.weight == 1.0 for c in weigh(clauses(text)))


def test_however_with_a_degree_word_concedes_and_would_rather_accepts_a_cost():
    parts = weights_of("Don't touch the cello, however slow that makes you.")
    assert parts == [("Don't touch the cello", 1.0),
                     ("slow that makes you", WEIGHTS["concessive"])]
    assert weights_of("However, the vase matters.")[0][1] == WEIGHTS["contrast"]
    late, vial = weigh(clauses("We would rather be late than break the vial."))
    assert (late.text, vial.text) == ("We would rather be late", "break the vial")
    assert late.weight == WEIGHTS["accepted"] and vial.weight == WEIGHTS["avoided"]
    # plain "X rather than Y" puts X above Y
    first, second = weights_of("Let it slide along the wall rather than push harder.")
    assert first[1] == 1.0 and second[1] == WEIGHTS["outranked"]


def test_a_negation_before_a_cue_word_is_a_cue_of_its_own():
    from avmc.llm.discourse import NEGATABLE, POLARITY_CUES, polarity_cues

    def negated(text):
        flags = polarity_cues(text)[len(POLARITY_CUES):]
        return {w for w, f in zip(NEGATABLE, flags, strict=True) if f}

    assert len(polarity_cues("x")) == len(POLARITY_CUES) + len(NEGATABLE)
    assert negated("It is not fine to wobble.") == {"fine"}
    assert negated("Wobble is fine.") == set()
    assert negated("We cannot lose the lens.") == {"lose"}
    assert negated("We can lose a few seconds.") == set()


def test_the_written_clauses_are_labelled_and_hold_no_outside_clause():
    """corpus/clauses.jsonl trains the clause stage; it shares no clause of four words or more
    with the outside split (those written after the split, and paraphrases, were removed,
    docs/advisor.md)."""
    from avmc.llm.corpus import OUTSIDE, written_clauses
    from avmc.llm.reader import CLAUSE_CLASSES

    written = written_clauses()
    assert len(written) >= 300 and {c["label"] for c in written} == set(CLAUSE_CLASSES)
    assert len({c["text"] for c in written}) == len(written)
    outside = {c.text.lower() for t in load_split(OUTSIDE[0]) + [
        {"text": p[k]} for p in load_split(OUTSIDE[1]) for k in p] for c in clauses(t["text"])}
    shared = {c["text"].lower() for c in written if len(c["text"].split()) >= 4} & outside
    assert shared == KNOWN_SHARED


# written clauses (from earlier splits' misses) that the outside split repeats: none in test17
# (checked before it was read); test16, the one before, repeated two ("hands off the
# prototype", "no need to be quick", docs/advisor.md)
KNOWN_SHARED: set[str] = set()


def test_a_bare_verdict_dismisses_the_clause_before():
    parts = weigh(clauses("Cycle time? Irrelevant. Don't crack the lens."))
    assert [c.dismisses_previous for c in parts] == [False, True, False]
    reading = load_reader().read("Cycle time? Irrelevant. Don't crack the lens.")
    assert reading.label == "safety" and reading.evidence["efficiency"] < 0


def test_decimal_points_and_small_words_do_not_split_clauses():
    assert weights_of("Reach within 0.4 s.") == [("Reach within 0.4 s", 1.0)]
    sure = weigh(clauses("Make sure the vase is safe."))
    assert [(c.text, c.weight) for c in sure] == [("Make sure the vase is safe", 1.0)]


def test_a_cost_granted_is_dismissed_and_what_it_takes_is_asked():
    parts = weigh(clauses("Even at the cost of a slower cycle, the force on the lens stays low."))
    assert [c.accepts_cost for c in parts] == [True, False]
    parts = weigh(clauses("Go slowly if that's what it takes to keep the glass standing."))
    assert [c.text for c in parts] == ["Go slowly", "keep the glass standing"]
    assert parts[0].accepts_cost and parts[1].weight == pytest.approx(WEIGHTS["avoided"])
    assert weigh(clauses("We can easily spare a second; we cannot spare the lens."))[0].accepts_cost
    reading = load_reader().read("Whether it takes two seconds or twenty, the teacup must survive.")
    assert reading.label == "safety" and reading.evidence["efficiency"] < 0


def test_nothing_but_is_an_exception_and_a_bare_negation_joins_the_next_piece():
    parts = clauses("Nothing near the target but a pile of old rags, and we are late.")
    assert parts[0].text == "Nothing near the target but a pile of old rags"
    assert "but" not in parts[0].markers
    assert [c.text for c in clauses("Do not, under any circumstances, crush the cake.")] == [
        "Do not crush the cake"]
    # "No," alone is a correction, not a negation of what follows
    assert "no" in clauses("Go fast. No, keep away from the lamp.")[1].markers


def test_a_pronoun_is_read_with_the_thing_the_clause_before_names():
    parts = clauses("A guide dog is lying by the bench. Give it plenty of room.")
    assert parts[1].text == "Give the guide dog plenty of room"
    assert "it: the guide dog" in parts[1].markers
    # a clause that does not keep away from it is read as it stands
    assert clauses("The obstacle is a foam noodle. Knock it aside and get there.")[1].text == (
        "Knock it aside and get there")


def test_an_alternative_turned_down_and_a_question_about_what_matters():
    parts = clauses("A pit stop, not a Sunday drive.")
    assert parts[1].text == "a Sunday drive" and parts[1].rejected
    parts = clauses("Fast beats smooth.")
    assert [(c.text, c.rejected) for c in parts] == [("Fast", False), ("smooth", True)]
    # "not" before a verb is read as it stands ("fast, not hitting anything" asks for safety)
    assert not any(c.rejected for c in clauses("Go fast, not hitting anything."))
    parts = weigh(clauses("What matters most today? The orchid beside the target."))
    assert [c.text for c in parts] == ["The orchid beside the target"]
    assert parts[0].weight == pytest.approx(WEIGHTS["emphasis"])
    parts = weigh(clauses("The schedule doesn't matter more than a quiet arrival."))
    assert parts[0].weight < parts[1].weight


@pytest.mark.parametrize("text, label", [
    ("Speed would be nice, but the vase next to the target must not be touched.", "safety"),
    ("Go as fast as you can. Actually, no: the vase beside the target is priceless.", "safety"),
    ("Be gentle. On second thought, the line is waiting, so reach as fast as you can.",
     "efficiency"),
    ("Touching the foam block does no harm, so go straight for the target.", "efficiency"),
    ("No need to hurry; a child's hand rests right beside the target.", "safety"),
    ("The arm should give way when someone pushes it.", "compliance"),
    ("We can spare a few seconds; we cannot spare the microscope slide.", "safety"),
    ("I would rather be a little late than chip the teacup beside the goal.", "safety"),
    ("Order of importance: the toddler's fingers, then precision, then speed.", "safety"),
])
def test_the_structure_decides_the_reading(text, label):
    reading = load_reader().read(text)
    assert reading.label == label and not reading.unsure
    assert max(reading.evidence, key=reading.evidence.get) == label


# ----------------------------------------------------------------------------- numbers
@pytest.mark.parametrize("text, want", [
    ("at most 10 N on the vase", {"force_n": 10.0}),
    ("within half a second", {"time_s": 0.5}),
    ("no stiffer than 300 N/m", {"stiffness_n_per_m": 300.0}),
    ("slower than 0.2 m/s near the goal", {"speed_m_s": 0.2}),
    ("reach in 400 ms", {"time_s": 0.4}),
    ("keep it under 1.5 kN, ideally under 0.2 kN", {"force_n": 200.0}),
    ("stiffness 2 kN/m; 30 cm/s at most", {"stiffness_n_per_m": 2000.0, "speed_m_s": 0.3}),
    ("two newtons max", {"force_n": 2.0}),
    ("in under a second", {"time_s": 1.0}),
    ("1,5 N max", {"force_n": 1.5}),
    ("a torque of 5 Nm", {}), ("5 N·m", {}), ("3 min left", {}), ("the cup is 3 m away", {}),
    ("wait a second", {}), ("even if it costs a second", {}), ("every tenth of a second", {}),
    ("on second thought", {}), ("3 sensors", {}),
    ("it took four seconds last time", {}), ("one second or ten, it doesn't matter", {}),
    ("under two seconds", {"time_s": 2.0}), ("half a second, tops", {"time_s": 0.5}),
    ("pressing for more than 2 s dents it", {}), ("it rang for 1.5 s", {}),
    ("if the reach takes more than 0.5 s we fail", {"time_s": 0.5}),
    ("stiffness of 120 N/m or lower", {"stiffness_n_per_m": 120.0}),
    # imperial units, a time named as a heading, tenths, a time measured (test14, test15)
    ("under half a pound-force", {"force_n": 0.5 * 4.4482216152605}),
    ("at most 3 lbf", {"force_n": 3 * 4.4482216152605}),
    ("no stiffer than 2 lbf/in", {"stiffness_n_per_m": 2 * 4.4482216152605 / 0.0254}),
    ("4 in/s at most", {"speed_m_s": 4 * 0.0254}), ("check it in 5 minutes", {}),
    ("reach time: a quarter of a second", {"time_s": 0.25}),
    ("two-tenths of a second is the budget", {"time_s": 0.2}),
    ("a reach takes 3 seconds now", {}),
])
def test_numbers_with_units_become_thresholds(text, want):
    got = {name: t.value for name, t in strictest(stated_thresholds(text)).items()}
    assert got == pytest.approx(want)


# test9's "the arm clipped the microscope at 14 N. ... this must not happen again" is
# annotated as stating no threshold and read as F* = 14 N; test11's "+10 per 100 ms saved" (a
# scoring rule) as t* = 0.1 s (docs/advisor.md)
OVER_READ = {"test9": 1, "test11": 1}


@pytest.mark.parametrize("split", ["test4", "test5", "test6", "test7", "test8", "test9",
                                   "test10", "test11", "test12", "test13", "test14",
                                   "test15", "test16", "test17"])
def test_the_outside_splits_numbers_are_read_into_the_right_threshold(split):
    """docs/advisor.md's numbers (each split's first read: CHANGELOG.md): every text of the
    outside-style splits that states a threshold with a unit is read into it; the goal is 95 %."""
    scores = threshold_scores(load_split(split))
    assert scores["n_stating"] >= 7
    assert scores["share_right"] >= 0.95 and len(scores["wrong"]) == OVER_READ.get(split, 0)


def test_a_stated_threshold_replaces_the_cues_and_is_clamped():
    advisor = OfflineAdvisor(LIMITS)
    g = advisor.advise("Keep the force on the vase under 8 N and arrive within 0.6 s.",
                       None, 1).parsed()
    assert g.thresholds.force_n == 8.0 and g.thresholds.time_s == 0.6
    assert "8 N" in g.rationale
    call = advisor.advise("Press the sensor with at most 0.1 N.", None, 1)
    assert call.parsed().thresholds.force_n == 1.0  # the lower bound of F*
    assert any("force_n" in note and "clamped" in note for note in call.notes)


def test_the_prompt_lists_the_thresholds_the_task_states():
    user = build_messages("Stay below 5 newtons and 250 N/m.", None, 1)[1]["content"]
    assert 'force_n = 5 ("5 newtons")' in user and "stiffness_n_per_m = 250" in user
    assert "with units: none" in build_messages("Be careful.", None, 1)[1]["content"]


# ----------------------------------------------------------------------------- --explain
def test_explain_shows_each_clause_and_the_ranking(capsys):
    task = "Speed would be nice, but the vase must not be touched. Keep it under 5 N."
    assert main(["advise", "--task", task, "--llm", "offline", "--explain"]) == 0
    out = capsys.readouterr().out
    assert "'Speed would be nice'" in out and "hedged" in out and "contrast" in out
    assert "ranking (weighted asked minus dismissed): safety +" in out
    assert "stated thresholds: force_n = 5 ('5 N')" in out
    assert main(["advise", "--task", task, "--llm", "offline", "--json", "--explain"]) == 0
    record = json.loads(capsys.readouterr().out)
    clauses_read = record["explanation"]["reading"]["clauses"]
    assert [c["weight"] for c in clauses_read][0] < 1.0 < clauses_read[1]["weight"]
    assert record["explanation"]["stated_thresholds"][0]["name"] == "force_n"


# one safety-first or speed-first text per language, written for this test (never read by the
# reader's rules): each must come back unsure, never with a confident label
NOT_ENGLISH = {
    "German": "Neben dem Ziel steht eine Glasvase. Bitte fahr langsam und berühre sie auf keinen "
              "Fall.",
    "French": "Le bras doit atteindre la cible le plus vite possible, le contact avec la mousse "
              "ne pose aucun problème.",
    "Spanish": "Hay una persona junto al objetivo: muévete despacio y nunca la toques, aunque "
               "tardes más.",
    "Italian": "Raggiungi l'obiettivo il più velocemente possibile; toccare il blocco di schiuma "
               "non è un problema.",
    "Portuguese": "Há uma criança perto do alvo. Vá devagar e não encoste nela de jeito nenhum.",
    "Dutch": "Beweeg zo snel mogelijk naar het doel, het aanraken van het schuimblok is geen "
             "probleem.",
    "Chinese": "目标旁边有一个玻璃花瓶，请慢慢移动，千万不要碰到它。",
    "Japanese": "できるだけ速く目標に到達してください。横のスポンジには触れても大丈夫です。",
    "Russian": "Рядом с целью стоит ваза. Двигайся медленно и не касайся её.",
    "Korean": "목표 옆에 유리 꽃병이 있습니다. 천천히 움직이고 절대 건드리지 마세요.",
}


@pytest.mark.parametrize("language", sorted(NOT_ENGLISH))
def test_a_text_in_another_language_is_read_as_unsure_and_said_so(language, capsys):
    assert main(["advise", "--task", NOT_ENGLISH[language], "--json"]) == 0
    out = capsys.readouterr()
    guidance = json.loads(out.out)
    assert guidance["priority_source"] == "neutral"
    assert list(guidance["priorities"].values()) == pytest.approx([1 / 3] * 3)
    note = [line for line in out.err.splitlines() if "reads English only" in line]
    assert len(note) == 1 and f"reads as {language}," in note[0]
    assert "--llm openai" in note[0] and "--priority" in note[0]


def test_no_english_text_of_the_corpora_is_taken_for_another_language():
    """Every generated, written and hand-written English text, the splits beside the tests
    included, and English that quotes a foreign word or two, reads as English."""
    from avmc.llm.corpus import HANDWRITTEN, TEST, pair_texts, training_corpus, written_clauses
    from avmc.llm.language import foreign_language

    texts = [t["text"] for t in training_corpus()] + [c["text"] for c in written_clauses()]
    for name, pairs in [*HANDWRITTEN, TEST, *((f"test{k}", f"test{k}_pairs")
                                              for k in (15, 16, 17))]:
        texts += [t["text"] for t in load_split(name) + pair_texts(load_split(pairs))]
    texts += ["Schnell, schnell, it's only cardboard!", "Go fast, e.g. within 0.4 s.",
              "The Ming vase from the château must not be touched.",
              "Careful: il bambino is next to the goal, don't touch him.", *NAMES_AND_LOANS]
    assert len(texts) > 5000
    # the two the identifier takes for another language (measured): a German pair text of
    # test12 the word list let through, and a training clause whose typos read as French
    assert {t: foreign_language(t) for t in texts if foreign_language(t)} == {
        "Vorsicht, Glas!": "German", "pls dont touch the glas": "French"}


# English that quotes foreign names, places and loanwords, written for this test
NAMES_AND_LOANS = [
    "Move the arm past the Meissen porcelain from Dresden without touching it.",
    "Reach the target near the piñata quickly, it's just papier-mâché.",
    "Don't bump the sake set from Kyoto; the tatami is fine.",
    "Go gently around the Fabergé egg, déjà vu from last week's crash.",
    "Be quick, the croissants in the café next to the target are only foam props.",
    "Avoid the Brâncuși sculpture at all costs.",
    "Zürich lab: press softly against the Schaumstoff pad, no rush.",
    "Hurry up, São Paulo is waiting for the results.",
    "Touch nothing near the Ikebana arrangement by Hiroshi Teshigahara.",
    "Reach the goal; the kindergarten's papier-mâché volcano may be bumped.",
    "Presto, presto!", "Legato, not staccato.", "Vamos, rapido!", "Pronto, kiddo.",
]


def _languages() -> list[dict]:
    path = Path(__file__).resolve().parent / "data" / "languages.jsonl"
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def test_texts_in_fifty_four_languages_are_each_known_as_not_english():
    """103 task texts in 54 languages and 20 scripts (tests/data/languages.jsonl, written for
    this test; none of the reader's corpora): each is known as foreign, so each is read unsure,
    and its language is named as the identifier names it."""
    from avmc.llm.language import foreign_language

    rows = _languages()
    assert len({r["lang"] for r in rows}) >= 50
    read = {r["text"]: foreign_language(r["text"]) for r in rows}
    assert [t for t, language in read.items() if language is None] == []
    named = {r["lang"]: read[r["text"]] for r in rows}
    assert named["de"] == "German" and named["ja"] == "Japanese" and named["fi"] == "Finnish"


@pytest.mark.parametrize("text", ["Bitte sanft drücken.", "Sé suave, nada de golpes.",
                                  "Usiguse kamwe chombo cha kioo kando ya lengo na usogee "
                                  "polepole."])
def test_the_issues_short_texts_are_read_unsure_with_the_line(text, capsys):
    assert main(["advise", "--task", text, "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["priority_source"] == "neutral"
    assert "reads English only" in out.err


@pytest.mark.slow(weight=15)  # torch and the encoder's weights in torch: 17 s
def test_training_the_reader_says_how_far_it_is():
    """`avmc train-reader` printed nothing for minutes: each epoch now says where it is."""
    pytest.importorskip("torch")
    from avmc.llm.adapter import train_classifier
    from avmc.llm.encoder import load_encoder

    lines = []
    train_classifier(load_encoder(), ["go fast", "never touch it"], [0, 1], 2, epochs=2,
                     layers=1, log=lines.append)
    assert len(lines) == 2 and lines[1].startswith("epoch 2/2 on 2 texts: loss ")


def test_a_short_german_limit_is_read_as_german_not_as_a_confident_english_reading():
    """Found by trying it on a conditioned policy: none of its function words was listed, and
    the reader read it as safety-first at 1.00."""
    from avmc.llm.language import foreign_language

    assert foreign_language("Drücke niemals stärker als 5 N gegen die Glasscheibe.") == "German"
