"""The offline advisor's task reader: which priority does a task description put first?

Eq. 10 embeds the task, z = Enc(T) (all-MiniLM-L6-v2, ``llm/encoder.py``). One mean-pooled
vector carries the topic of a text, not its polarity ("speed does not matter" lies next to
"speed matters"), and people rank their wishes with the structure of a sentence ("X would be
nice, but Y"; "go fast. Actually, no: ..."). So the reader reads clauses and lets the
structure rank them, in three steps:

1. ``llm/discourse.py`` splits the text into clauses and weighs each by its discourse markers
   (a contrast outranks what came before, a correction withdraws it, a hedge or a conceded
   clause counts less, emphasis and a condition more);
2. each clause's embedding (by the encoder with the reader's adapter merged in,
   ``llm/adapter.py``: low-rank updates trained on the clause corpus and the one-clause
   hand-written texts) is read as a **topic**
   (safety, compliance, efficiency or neutral) times a **polarity** (asks for it or dismisses
   it; from the embedding, polarity words and those words negated, learnt across topics so
   "acceptable" dismisses speed as it dismisses contact and "not fine" asks for either);
   a clause stating a threshold with a unit ("under 5 N") asks for its priority;
3. the text's class (safety, compliance, efficiency or ``balanced``: no priority stated) is a
   logistic regression on the weighted sum of the clauses' asked-minus-dismissed readings and
   their class probabilities: the ranking is the weighted evidence (``Reading.evidence``);
4. since the sixteenth reader, a **whole-text model** reads the text as one: the encoder with
   a second adapter of its own and a 4-class head, fine-tuned on the generated and the
   hand-written texts. The reading's class probabilities are the normalised product of the
   two (``Reading.discourse_probabilities`` times ``Reading.whole_text_probabilities``).

The adapters, both learnt stages (multinomial logistic regressions) and the head are trained on the
project's corpus (``llm/corpus``: generated clauses and texts, hand-written clauses, and the
hand-written sets already read as tests) by ``avmc train-reader``. The reading is **unsure**
when the top class is ``balanced`` or its probability is below ``CONFIDENT``; the advisor then
uses equal priorities, the documented neutral baseline, and says why. The weights ship with
the package (``reader.npz``, 2.7 MB, nearly all of it the two adapters' factors); their accuracy on
held-out text is in docs/advisor.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from avmc.errors import InputError
from avmc.llm import discourse
from avmc.llm.adapter import EPOCHS, HEAD_SCALE, PREFIX, RANK
from avmc.llm.corpus import CLASSES, PRIORITIES
from avmc.llm.language import foreign_language
from avmc.llm.quantities import stated_thresholds

__all__ = ["CLAUSE_CLASSES", "CONFIDENT", "Reading", "TaskReader", "clauses",
           "cross_validate_reader", "load_reader", "reader_scores", "save_weights",
           "train_reader"]

CLAUSE_CLASSES = (*[f"{c}+" for c in PRIORITIES], *[f"{c}-" for c in PRIORITIES], "neutral")
# below this the reader says it is unsure: on the development texts (test4 once read, and 94
# written for development) readings under 0.5 were right 3 times in 8, those above 90 times in
# 100 (set for the fifth reader, kept since)
CONFIDENT = 0.5
WEIGHTS_FILE = "reader.npz"
# the discourse-weighted clause readings enter the text stage this much larger than the unit
# embedding's coordinates, so the L2 penalty lets them decide where they are clear
DISCOURSE_SCALE = 4.0
CUE_SCALE = 0.3  # a polarity cue's feature, against the unit embedding's coordinates
# the encoder's adapted layers (llm/adapter.py): all six scored best left-one-set-out
ADAPTER_LAYERS = 6
# the whole-text model (since the sixteenth reader): the encoder with a second adapter of its
# own, fine-tuned with a 4-class head on whole texts (the generated texts and the hand-written
# training sets, these ``WHOLE_TEXT_COPIES`` times) for ``WHOLE_TEXT_EPOCHS`` epochs; the first
# setting tried, not tuned. Its probabilities multiply the discourse reading's, raised to
# ``WHOLE_TEXT_WEIGHT`` (1: a product of the two; docs/advisor.md has the sweep)
WHOLE_TEXT_PREFIX = "text_adapter/"
WHOLE_TEXT_COPIES = 2
WHOLE_TEXT_EPOCHS = 2
WHOLE_TEXT_WEIGHT = 1.0
# a stated threshold is evidence for its priority ("under 5 N": safety)
EVIDENCE_OF_THRESHOLD = {"force_n": "safety", "stiffness_n_per_m": "compliance",
                         "speed_m_s": "compliance", "time_s": "efficiency"}


def clauses(text: str) -> list[str]:
    """The clauses of a task description (at least one), ``llm/discourse.py``."""
    return [c.text for c in discourse.clauses(text)]


def clause_features(embeddings: np.ndarray, texts: list[str]) -> np.ndarray:
    """A clause as the clause stage sees it: its embedding and its polarity cues."""
    cues = np.array([discourse.polarity_cues(t) for t in texts]).reshape(len(texts), -1)
    return np.hstack([embeddings, CUE_SCALE * cues])


EFFICIENCY = PRIORITIES.index("efficiency")
_SPEED_WORD = re.compile(r"\b(?:speed|velocity)\b", re.IGNORECASE)


def stated_evidence(names: set[str]) -> np.ndarray:
    """Per priority, 1 where a threshold of it is stated (``names``: the thresholds a text
    states with a number and unit, ``quantities.stated_thresholds``)."""
    named = {EVIDENCE_OF_THRESHOLD[n] for n in names}
    return np.array([float(c in named) for c in PRIORITIES])


def _stated(text: str) -> set[str]:
    return {s.name for s in stated_thresholds(text)}


@dataclass(frozen=True)
class Reading:
    """What the reader made of a task: priorities (sum 1; equal when unsure) and why."""

    priorities: dict[str, float]
    label: str  # the top class: safety, compliance, efficiency or balanced
    confidence: float  # the top class's probability
    unsure: bool
    probabilities: dict[str, float]  # every class, as the reader gave them
    # the two readings that ``probabilities`` combines (their normalised product): the clauses
    # ranked by discourse, and the whole text by the fine-tuned encoder (empty without one)
    discourse_probabilities: dict[str, float] = field(default_factory=dict)
    whole_text_probabilities: dict[str, float] = field(default_factory=dict)
    clauses: list[dict] = field(default_factory=list)  # each clause and how it was read
    # per priority, asked minus dismissed over the clauses, weighted by discourse: the ranking
    evidence: dict[str, float] = field(default_factory=dict)
    note: str = ""
    language: str | None = None  # the language it is written in, if not English (unsure)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def fit_logistic(x: np.ndarray, y: np.ndarray, n_classes: int, l2: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Multinomial logistic regression with an L2 penalty (L-BFGS); (W (k, d), b (k,))."""
    from scipy.optimize import minimize

    n, d = x.shape
    onehot = np.eye(n_classes)[y]

    def loss(theta):
        w, b = theta[: n_classes * d].reshape(n_classes, d), theta[n_classes * d:]
        p = _softmax(x @ w.T + b)
        value = -np.sum(onehot * np.log(p + 1e-12)) / n + 0.5 * l2 * np.sum(w * w)
        grad_z = (p - onehot) / n
        grad_w = grad_z.T @ x + l2 * w
        return value, np.concatenate([grad_w.ravel(), grad_z.sum(0)])

    result = minimize(loss, np.zeros(n_classes * (d + 1)), jac=True, method="L-BFGS-B",
                      options={"maxiter": 2000})
    theta = result.x
    return theta[: n_classes * d].reshape(n_classes, d), theta[n_classes * d:]


class TaskReader:
    """The two-stage reader of the module docstring (weights from ``train_reader``)."""

    def __init__(self, weights: dict[str, np.ndarray]) -> None:
        self.w = {k: np.asarray(v) for k, v in weights.items()}
        self._encoders: dict[str, object] = {}  # adapted encoders, by their factors' prefix

    def _encoder(self, prefix: str):
        """The encoder with the factors stored under ``prefix`` merged in (built once)."""
        if prefix not in self._encoders:
            from avmc.llm.adapter import factors_in
            from avmc.llm.encoder import load_encoder

            self._encoders[prefix] = load_encoder().adapted(factors_in(self.w, prefix))
        return self._encoders[prefix]

    def embed(self, texts: list[str]) -> np.ndarray:
        """The clauses' embeddings by the encoder with this reader's adapter merged in."""
        return self._encoder(PREFIX).encode(list(texts))

    def whole_text_probabilities(self, texts: list[str]) -> np.ndarray | None:
        """(n, 4) over CLASSES by the whole-text model (the encoder with its own adapter and
        head); None for a reader without one."""
        if "text_model_w" not in self.w:
            return None
        z = self._encoder(WHOLE_TEXT_PREFIX).encode(list(texts))
        return _softmax(HEAD_SCALE * z @ self.w["text_model_w"].T + self.w["text_model_b"])

    def _clause_probabilities(self, embeddings: np.ndarray, texts: list[str]) -> np.ndarray:
        """(n, 7) over CLAUSE_CLASSES: the topic (a priority or neutral, from the embedding)
        times the polarity (asks or dismisses, from the embedding and the polarity cues)."""
        topic = _softmax(embeddings @ self.w["topic_w"].T + self.w["topic_b"])
        polarity = _softmax(clause_features(embeddings, texts) @ self.w["polarity_w"].T
                            + self.w["polarity_b"])
        k = len(PRIORITIES)
        return np.hstack([topic[:, :k] * polarity[:, :1], topic[:, :k] * polarity[:, 1:],
                          topic[:, k:]])

    def features(self, texts: list[str]
                 ) -> tuple[np.ndarray, list[list[discourse.Clause]], np.ndarray]:
        """The text stage's inputs (one row per text: the discourse-weighted clause readings,
        asked minus dismissed per priority, and their class probabilities; the priorities
        whose thresholds it states), the weighed clauses and each clause's probabilities."""
        split = [discourse.weigh(discourse.clauses(t)) for t in texts]
        flat = [c.text for parts in split for c in parts]
        per_clause = self._clause_probabilities(self.embed(flat), flat)
        rows, k = [], 0
        for text, parts in zip(texts, split, strict=True):
            p = per_clause[k : k + len(parts)]
            k += len(parts)
            net = p[:, :3] - p[:, 3:6]
            # a clause that states a threshold with a unit asks for its priority
            stated = [_stated(c.text) for c in parts]
            net = np.clip(net + np.array([stated_evidence(n) for n in stated]), -1.0, 1.0)
            for i, c in enumerate(parts):  # "Cycle time? Irrelevant.": the verdict flips it
                if c.dismisses_previous and i > 0:
                    net[i], net[i - 1] = -np.abs(net[i - 1]) * (net[i - 1] > 0), 0.0
                if c.accepts_cost:  # "even at the cost of cycle time": a cost granted
                    net[i] = -np.abs(net[i])
                if c.rejected:  # "a pit stop, not a Sunday drive": the opposite is asked
                    net[i] = -net[i]
                # "end speed no higher than 3 cm/s": a limit on speed asks for a slower arm,
                # whatever "speed" makes the embedding say; so does the heading that names
                # the speed limited ("Approach speed near the goal: under 3 cm per second")
                if "speed_m_s" in stated[i]:
                    net[i, EFFICIENCY] = -abs(net[i, EFFICIENCY])
                    if i > 0 and not c.opens_sentence and _SPEED_WORD.search(parts[i - 1].text):
                        net[i - 1, EFFICIENCY] = -abs(net[i - 1, EFFICIENCY])
            w = np.array([c.weight for c in parts])
            rows.append(np.concatenate([DISCOURSE_SCALE * (w @ net / w.sum()),
                                        w @ p / w.sum(), stated_evidence(_stated(text))]))
        return np.array(rows), split, per_clause

    def read_many(self, texts: list[str]) -> list[Reading]:
        """One :class:`Reading` per task description (the encoder runs once for all)."""
        if any(not t or not t.strip() for t in texts):
            raise InputError("a task description is empty")
        x, split, per_clause = self.features(texts)
        by_discourse = _softmax(x @ self.w["text_w"].T + self.w["text_b"])
        whole = self.whole_text_probabilities(texts)
        if whole is None:
            probabilities = by_discourse
        else:  # the product of the two readings, renormalised
            probabilities = by_discourse * whole ** WHOLE_TEXT_WEIGHT
            probabilities /= probabilities.sum(1, keepdims=True)
        readings, k = [], 0
        for i, (text_p, parts, row) in enumerate(zip(probabilities, split, x, strict=True)):
            clause_p = per_clause[k : k + len(parts)]
            k += len(parts)
            top = int(text_p.argmax())
            label, confidence = CLASSES[top], float(text_p[top])
            language = foreign_language(texts[i])
            unsure = label == "balanced" or confidence < CONFIDENT or language is not None
            if unsure:
                priorities = dict.fromkeys(PRIORITIES, 1.0 / len(PRIORITIES))
                note = (not_english(language) if language is not None else
                        "no priority stated: equal priorities" if label == "balanced" else
                        f"unsure (top class {label} at {confidence:.2f} < {CONFIDENT}): "
                        f"equal priorities")
            else:
                p = text_p[: len(PRIORITIES)] / text_p[: len(PRIORITIES)].sum()
                priorities = {c: float(v) for c, v in zip(PRIORITIES, p, strict=True)}
                note = f"{label} first ({confidence:.2f})"
            readings.append(Reading(
                priorities=priorities, label=label, confidence=confidence, unsure=unsure,
                probabilities={c: float(v) for c, v in zip(CLASSES, text_p, strict=True)},
                discourse_probabilities={c: float(v) for c, v in zip(
                    CLASSES, by_discourse[i], strict=True)},
                whole_text_probabilities={} if whole is None else {
                    c: float(v) for c, v in zip(CLASSES, whole[i], strict=True)},
                clauses=[{"clause": c.text, "read_as": CLAUSE_CLASSES[int(q.argmax())],
                          "p": float(q.max()), "weight": c.weight, "markers": c.markers}
                         for c, q in zip(parts, clause_p, strict=True)],
                evidence={c: float(v) / DISCOURSE_SCALE
                          for c, v in zip(PRIORITIES, row[: len(PRIORITIES)], strict=True)},
                note=note, language=language))
        return readings

    def read(self, text: str) -> Reading:
        return self.read_many([text])[0]


def not_english(language: str) -> str:
    """What an unsure reading of a text in another language says (and the advisor prints)."""
    return (f"the task reads as {language}, and the offline reader reads English only: equal "
            f"priorities; use --llm openai to read it, or state --priority")


@lru_cache(maxsize=1)
def load_reader() -> TaskReader:
    """The reader with the weights shipped in the package."""
    path = resources.files("avmc.llm").joinpath(WEIGHTS_FILE)
    with path.open("rb") as f:
        data = np.load(f)
        return TaskReader({k: data[k] for k in data.files})


# the one-clause hand-written texts the adapter trains on, each this many times (as the written
# clauses are, ``corpus.clause_corpus``); since the fifteenth reader (docs/advisor.md)
PEOPLE_COPIES = 4


def _clause_stage(seed: int, clause_l2: float, adapter_layers: int = ADAPTER_LAYERS, log=None
                  ) -> tuple[TaskReader, float, int]:
    """The reader with its clause stage trained (text stage empty), its training accuracy and
    the number of clauses: the encoder's adapter on the clause corpus and the one-clause
    hand-written texts (``adapter_layers`` of its layers; 0: none), then the topic and
    polarity read-outs on the adapted embeddings."""
    from avmc.llm.adapter import train_adapter
    from avmc.llm.corpus import clause_corpus, handwritten_training
    from avmc.llm.encoder import load_encoder

    generated = clause_corpus(seed)
    # the hand-written training texts that are one clause: people's own phrasing of asking for
    # a priority (their label is that priority's "+")
    people = [{"text": d["text"], "label": f"{d['label']}+"} for d in handwritten_training()
              if d["label"] in PRIORITIES and len(discourse.clauses(d["text"])) == 1]
    adapted_on = generated + people * PEOPLE_COPIES
    adapter = {} if adapter_layers == 0 else train_adapter(
        load_encoder(), [i["text"] for i in adapted_on],
        [CLAUSE_CLASSES.index(i["label"]) for i in adapted_on], len(CLAUSE_CLASSES), seed,
        layers=adapter_layers, log=None if log is None else lambda m: log(f"clause adapter: {m}"))
    clause_items = generated + people
    texts = [i["text"] for i in clause_items]
    vectors = TaskReader(adapter).embed(texts)
    topics = (*PRIORITIES, "neutral")
    topic_y = np.array([topics.index(i["label"].rstrip("+-")) for i in clause_items])
    topic_w, topic_b = fit_logistic(vectors, topic_y, len(topics), clause_l2)
    signed = np.array([i["label"] != "neutral" for i in clause_items])
    polarity_y = np.array([int(i["label"].endswith("-")) for i in clause_items])[signed]
    polarity_w, polarity_b = fit_logistic(clause_features(vectors, texts)[signed], polarity_y, 2,
                                          clause_l2)
    reader = TaskReader({**adapter, "topic_w": topic_w, "topic_b": topic_b,
                         "polarity_w": polarity_w, "polarity_b": polarity_b,
                         "text_w": np.zeros((len(CLASSES), 1)), "text_b": np.zeros(len(CLASSES))})
    cy = np.array([CLAUSE_CLASSES.index(i["label"]) for i in clause_items])
    accuracy = float(np.mean(reader._clause_probabilities(vectors, texts).argmax(1) == cy))
    return reader, accuracy, len(clause_items)


def _labels(items: list[dict]) -> np.ndarray:
    return np.array([CLASSES.index(d["label"]) for d in items])


def _fit_text_stage(x_generated: np.ndarray, y_generated: np.ndarray, x_written: np.ndarray,
                    y_written: np.ndarray, weight: int, l2: float, safety_bias: float
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """(W, b, training accuracy of the fit) of the text stage, each hand-written row repeated
    ``weight`` times, ``safety_bias`` then added to the safety log-odds."""
    x = np.vstack([x_generated] + [x_written] * weight)
    y = np.concatenate([y_generated] + [y_written] * weight)
    w, b = fit_logistic(x, y, len(CLASSES), l2)
    accuracy = float(np.mean(_softmax(x @ w.T + b).argmax(1) == y))
    b[CLASSES.index("safety")] += safety_bias
    return w, b, accuracy


# added to the text stage's safety log-odds: a safety-first text read as speed-first is the
# worst miss (the arm hurries past what it should spare), so the decision counts it twice;
# 0.5 made the fewest such doubled misses on the strict left-one-set-out cross-validation of
# the fourteen read sets (0 to 1 in steps of 1/8; docs/advisor.md). It shifts every text's
# safety odds alike, so a pair's order is unchanged
SAFETY_BIAS = 0.5
# the clause stage's L2 penalty: at 1e-3 it fit 89 % of its training clauses and misread
# "we can lose a few seconds"; 1e-5 fits 99.6 % and scored best left-one-set-out
# (docs/advisor.md)
CLAUSE_L2 = 1e-5


def train_reader(seed: int = 0, texts: int = 3000, clause_l2: float = CLAUSE_L2,
                 text_l2: float = 1e-4, handwritten_weight: int = 30,
                 safety_bias: float = SAFETY_BIAS, log=None
                 ) -> tuple[dict[str, np.ndarray], dict]:
    """Train the clause stage on the generated clauses and the text stage on the generated
    texts plus the hand-written training sets, each of those repeated ``handwritten_weight``
    times (0: generated only; 30 and text_l2 1e-4 won :func:`cross_validate_reader`,
    docs/advisor.md), ``safety_bias`` added to the safety log-odds; (weights, a record with
    the corpus sizes and the training accuracy). ``log``: progress, a line an epoch."""
    from avmc.llm.corpus import handwritten_training, training_corpus

    reader, clause_accuracy, n_clauses = _clause_stage(seed, clause_l2, log=log)
    generated, written = training_corpus(texts, seed), handwritten_training()
    x, _, _ = reader.features([d["text"] for d in generated + written])
    text_w, text_b, train_accuracy = _fit_text_stage(
        x[: len(generated)], _labels(generated), x[len(generated):], _labels(written),
        handwritten_weight, text_l2, safety_bias)
    if log is not None:
        log(f"text stage fitted on {len(generated)} generated and {len(written)} written texts")
    whole = _whole_text_model(seed, generated, written, log)
    weights = {**reader.w, "text_w": text_w, "text_b": text_b, **whole}
    return weights, {"seed": seed, "texts": len(generated), "handwritten_texts": len(written),
                     "handwritten_weight": handwritten_weight, "clauses": n_clauses,
                     "train_accuracy": train_accuracy, "clause_train_accuracy": clause_accuracy,
                     "clause_l2": clause_l2, "text_l2": text_l2, "safety_bias": safety_bias,
                     "adapter": {"layers": ADAPTER_LAYERS, "rank": RANK, "epochs": EPOCHS,
                                 "people_copies": PEOPLE_COPIES},
                     "whole_text_model": {"layers": ADAPTER_LAYERS, "rank": RANK,
                                          "epochs": WHOLE_TEXT_EPOCHS,
                                          "handwritten_copies": WHOLE_TEXT_COPIES,
                                          "weight": WHOLE_TEXT_WEIGHT}}


def _whole_text_model(seed: int, generated: list[dict], written: list[dict], log=None
                      ) -> dict[str, np.ndarray]:
    """The whole-text model's weights: a second adapter of the encoder (under
    ``WHOLE_TEXT_PREFIX``) and its 4-class head, trained on whole texts (the generated ones and
    the hand-written ones ``WHOLE_TEXT_COPIES`` times)."""
    from avmc.llm.adapter import train_classifier
    from avmc.llm.encoder import load_encoder

    items = generated + written * WHOLE_TEXT_COPIES
    factors, head_w, head_b = train_classifier(
        load_encoder(), [d["text"] for d in items], _labels(items).tolist(), len(CLASSES), seed,
        layers=ADAPTER_LAYERS, epochs=WHOLE_TEXT_EPOCHS, prefix=WHOLE_TEXT_PREFIX,
        log=None if log is None else lambda m: log(f"whole-text model: {m}"))
    return {**factors, "text_model_w": head_w, "text_model_b": head_b}


def cross_validate_reader(weights: tuple[int, ...] = (0, 3, 10, 30), l2s: tuple[float, ...] = (
        1e-4, 1e-3, 3e-3), seed: int = 0, texts: int = 3000, clause_l2: float = CLAUSE_L2
        ) -> list[dict]:
    """Leave one hand-written training set out: for each (weight, text_l2), train on the
    generated texts and the other sets, score on the one left out (the test split is not
    touched); one row per setting, with the scores per left-out set and their mean. It scores
    the discourse reading alone, the one whose settings it chooses: the whole-text model is
    trained once, not per fold (that would take about 2.5 min a fold; docs/advisor.md)."""
    from avmc.llm.corpus import HANDWRITTEN, handwritten_training, load, training_corpus

    reader, _, _ = _clause_stage(seed, clause_l2)
    generated = training_corpus(texts, seed)
    x_generated, _, _ = reader.features([d["text"] for d in generated])
    sets = {texts_name: handwritten_training(((texts_name, pairs),))
            for texts_name, pairs in HANDWRITTEN}
    features = {name: reader.features([d["text"] for d in items])[0]
                for name, items in sets.items()}
    rows = []
    for weight in weights:
        for l2 in l2s:
            scores = {}
            for held, held_pairs in HANDWRITTEN:
                others = [n for n in sets if n != held]
                w, b, _ = _fit_text_stage(
                    x_generated, _labels(generated), np.vstack([features[n] for n in others]),
                    np.concatenate([_labels(sets[n]) for n in others]), weight, l2, SAFETY_BIAS)
                s = reader_scores(TaskReader({**reader.w, "text_w": w, "text_b": b}),
                                  load(held), load(held_pairs))
                scores[held] = (s["largest_lambda_on_label"], s["pairs_safety_ratio_higher"])
            rows.append({"handwritten_weight": weight, "text_l2": l2, "held_out": scores,
                         "mean": [float(np.mean([v[k] for v in scores.values()]))
                                  for k in (0, 1)]})
    return rows


def save_weights(weights: dict[str, np.ndarray], path: Path) -> Path:
    path = Path(path)
    np.savez_compressed(path, **{k: v.astype(np.float32) for k, v in weights.items()})
    return path


def reader_scores(reader: TaskReader, items: list[dict], pairs: list[dict] | None = None
                  ) -> dict:
    """On labelled texts: how often the largest priority (so the largest lambda) is the
    label's (an unsure reading gives equal priorities: a miss), the confusion matrix (rows:
    label, columns: what was read, "unsure" last) and, on safety-first / speed-first pairs, how
    often the safety text's safety/efficiency ratio is the higher."""
    readings = reader.read_many([i["text"] for i in items])
    columns = [*PRIORITIES, "unsure"]
    confusion = {label: dict.fromkeys(columns, 0) for label in PRIORITIES}
    hits = 0
    for item, reading in zip(items, readings, strict=True):
        read = "unsure" if reading.unsure else max(reading.priorities,
                                                  key=reading.priorities.get)
        confusion[item["label"]][read] += 1
        hits += read == item["label"]
    scores = {"n": len(items), "largest_lambda_on_label": hits / len(items),
              "confusion": confusion,
              "misses": [{"text": i["text"], "label": i["label"], "read": r.note}
                         for i, r in zip(items, readings, strict=True)
                         if (r.unsure or max(r.priorities, key=r.priorities.get) != i["label"])]}
    if pairs:
        safe = reader.read_many([p["safety"] for p in pairs])
        fast = reader.read_many([p["speed"] for p in pairs])

        def ratio(r: Reading) -> float:
            return r.priorities["safety"] / max(r.priorities["efficiency"], 1e-12)

        scores["pairs_n"] = len(pairs)
        scores["pairs_safety_ratio_higher"] = float(np.mean([ratio(a) > ratio(b)
                                                             for a, b in zip(safe, fast,
                                                                             strict=True)]))
    return scores


def scored_reader(seed: int = 0, texts: int = 3000, handwritten_weight: int = 30, log=None
                  ) -> tuple[dict[str, np.ndarray], dict]:
    """(weights, record) of :func:`train_reader`, the record with the trained reader's scores
    on every hand-written training set (a check of the fit) and on the test split (the score)."""
    from avmc.llm.corpus import HANDWRITTEN, TEST, load

    weights, record = train_reader(seed, texts, handwritten_weight=handwritten_weight, log=log)
    reader = TaskReader(weights)
    for texts_name, pairs in HANDWRITTEN:
        record[f"train_{texts_name}"] = reader_scores(reader, load(texts_name), load(pairs))
    record["test"] = reader_scores(reader, load(TEST[0]), load(TEST[1]))
    return weights, record
