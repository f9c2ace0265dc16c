"""The offline advisor's task reader: which priority does a task description put first?

Eq. 10 embeds the task, z = Enc(T) (all-MiniLM-L6-v2, ``llm/encoder.py``). One mean-pooled
vector carries the topic of a text, not its polarity ("speed does not matter" lies next to
"speed matters"), and a text often states its priority in one clause and dismisses another in
the next. So the reader has two stages, both multinomial logistic regressions on the encoder's
embeddings, trained on the project's corpus (``llm/corpus``: generated texts and the
hand-written sets already read as tests) by ``avmc train-reader``:

1. every clause of the text (split at sentence ends, ",", ";", ":" and "but", "however", "so",
   "though", "as long as", ...) is read as asking for a priority (``safety+``), dismissing one
   (``safety-``) or neither (``neutral``);
2. the text's class (safety, compliance, efficiency or ``balanced``: no priority stated) comes
   from its whole embedding and the clauses' readings: per priority, asked minus dismissed,
   summed over the clauses, in the first and in the last clause.

The reading is **unsure** when the top class is ``balanced`` or its probability is below
``CONFIDENT``; the advisor then uses equal priorities, the documented neutral baseline, and
says why. The weights ship with the package (``reader.npz``, a few hundred kB); their accuracy
on held-out text is in docs/advisor.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from avmc.errors import InputError
from avmc.llm.corpus import CLASSES, PRIORITIES

__all__ = ["CLAUSE_CLASSES", "CONFIDENT", "Reading", "TaskReader", "clauses",
           "cross_validate_reader", "load_reader", "reader_scores", "save_weights",
           "train_reader"]

CLAUSE_CLASSES = (*[f"{c}+" for c in PRIORITIES], *[f"{c}-" for c in PRIORITIES], "neutral")
CONFIDENT = 0.4  # below this the reader says it is unsure (chosen on the validation split)
WEIGHTS_FILE = "reader.npz"
_SPLIT = re.compile(
    r"[.;!?:,]+|\s+\b(?:but|however|so|while|whereas|though|although|as long as|unless|yet|"
    r"even if|even though)\b", re.IGNORECASE)


def clauses(text: str) -> list[str]:
    """The clauses of a task description (at least one)."""
    parts = [p.strip(" ,") for p in _SPLIT.split(text) if p]
    return [p for p in parts if len(p) > 2] or [text.strip()]


@dataclass(frozen=True)
class Reading:
    """What the reader made of a task: priorities (sum 1; equal when unsure) and why."""

    priorities: dict[str, float]
    label: str  # the top class: safety, compliance, efficiency or balanced
    confidence: float  # the top class's probability
    unsure: bool
    probabilities: dict[str, float]  # every class, as the reader gave them
    clauses: list[dict] = field(default_factory=list)  # each clause and how it was read
    note: str = ""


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

    def _clause_probabilities(self, embeddings: np.ndarray) -> np.ndarray:
        return _softmax(embeddings @ self.w["clause_w"].T + self.w["clause_b"])

    def features(self, texts: list[str]) -> tuple[np.ndarray, list[list[str]], np.ndarray]:
        from avmc.llm.encoder import embed

        split = [clauses(t) for t in texts]
        flat = [c for parts in split for c in parts]
        vectors = embed(list(texts) + flat)
        whole, per_clause = vectors[: len(texts)], self._clause_probabilities(vectors[len(texts):])
        rows, k = [], 0
        for parts in split:
            p = per_clause[k : k + len(parts)]
            k += len(parts)
            net = p[:, :3] - p[:, 3:6]
            rows.append(np.concatenate([net.sum(0), net[0], net[-1], p.sum(0)]))
        return np.hstack([whole, np.array(rows)]), split, per_clause

    def read_many(self, texts: list[str]) -> list[Reading]:
        """One :class:`Reading` per task description (the encoder runs once for all)."""
        if any(not t or not t.strip() for t in texts):
            raise InputError("a task description is empty")
        x, split, per_clause = self.features(texts)
        probabilities = _softmax(x @ self.w["text_w"].T + self.w["text_b"])
        readings, k = [], 0
        for text_p, parts in zip(probabilities, split, strict=True):
            clause_p = per_clause[k : k + len(parts)]
            k += len(parts)
            top = int(text_p.argmax())
            label, confidence = CLASSES[top], float(text_p[top])
            unsure = label == "balanced" or confidence < CONFIDENT
            if unsure:
                priorities = dict.fromkeys(PRIORITIES, 1.0 / len(PRIORITIES))
                note = ("no priority stated: equal priorities" if label == "balanced" else
                        f"unsure (top class {label} at {confidence:.2f} < {CONFIDENT}): "
                        f"equal priorities")
            else:
                p = text_p[: len(PRIORITIES)] / text_p[: len(PRIORITIES)].sum()
                priorities = {c: float(v) for c, v in zip(PRIORITIES, p, strict=True)}
                note = f"{label} first ({confidence:.2f})"
            readings.append(Reading(
                priorities=priorities, label=label, confidence=confidence, unsure=unsure,
                probabilities={c: float(v) for c, v in zip(CLASSES, text_p, strict=True)},
                clauses=[{"clause": c, "read_as": CLAUSE_CLASSES[int(q.argmax())],
                          "p": float(q.max())} for c, q in zip(parts, clause_p, strict=True)],
                note=note))
        return readings

    def read(self, text: str) -> Reading:
        return self.read_many([text])[0]


@lru_cache(maxsize=1)
def load_reader() -> TaskReader:
    """The reader with the weights shipped in the package."""
    path = resources.files("avmc.llm").joinpath(WEIGHTS_FILE)
    with path.open("rb") as f:
        data = np.load(f)
        return TaskReader({k: data[k] for k in data.files})


def _clause_stage(seed: int, clause_l2: float) -> tuple[TaskReader, float, int]:
    """The reader with its clause stage trained (text stage empty), its training accuracy and
    the number of clauses."""
    from avmc.llm.corpus import clause_corpus
    from avmc.llm.encoder import embed

    clause_items = clause_corpus(seed)
    cx = embed([i["text"] for i in clause_items])
    cy = np.array([CLAUSE_CLASSES.index(i["label"]) for i in clause_items])
    clause_w, clause_b = fit_logistic(cx, cy, len(CLAUSE_CLASSES), clause_l2)
    reader = TaskReader({"clause_w": clause_w, "clause_b": clause_b,
                         "text_w": np.zeros((len(CLASSES), 1)), "text_b": np.zeros(len(CLASSES))})
    accuracy = float(np.mean(_softmax(cx @ clause_w.T + clause_b).argmax(1) == cy))
    return reader, accuracy, len(clause_items)


def _labels(items: list[dict]) -> np.ndarray:
    return np.array([CLASSES.index(d["label"]) for d in items])


def _fit_text_stage(x_generated: np.ndarray, y_generated: np.ndarray, x_written: np.ndarray,
                    y_written: np.ndarray, weight: int, l2: float
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """(W, b, training accuracy) of the text stage, each hand-written row repeated ``weight``
    times."""
    x = np.vstack([x_generated] + [x_written] * weight)
    y = np.concatenate([y_generated] + [y_written] * weight)
    w, b = fit_logistic(x, y, len(CLASSES), l2)
    return w, b, float(np.mean(_softmax(x @ w.T + b).argmax(1) == y))


def train_reader(seed: int = 0, texts: int = 3000, clause_l2: float = 1e-3,
                 text_l2: float = 1e-3, handwritten_weight: int = 30
                 ) -> tuple[dict[str, np.ndarray], dict]:
    """Train the clause stage on the generated clauses and the text stage on the generated
    texts plus the hand-written training sets, each of those repeated ``handwritten_weight``
    times (0: generated only; 30 and text_l2 1e-3 won :func:`cross_validate_reader`,
    docs/advisor.md); (weights, a record with the corpus sizes and the training accuracy)."""
    from avmc.llm.corpus import handwritten_training, training_corpus

    reader, clause_accuracy, n_clauses = _clause_stage(seed, clause_l2)
    generated, written = training_corpus(texts, seed), handwritten_training()
    x, _, _ = reader.features([d["text"] for d in generated + written])
    text_w, text_b, train_accuracy = _fit_text_stage(
        x[: len(generated)], _labels(generated), x[len(generated):], _labels(written),
        handwritten_weight, text_l2)
    weights = {**reader.w, "text_w": text_w, "text_b": text_b}
    return weights, {"seed": seed, "texts": len(generated), "handwritten_texts": len(written),
                     "handwritten_weight": handwritten_weight, "clauses": n_clauses,
                     "train_accuracy": train_accuracy, "clause_train_accuracy": clause_accuracy,
                     "clause_l2": clause_l2, "text_l2": text_l2}


def cross_validate_reader(weights: tuple[int, ...] = (0, 3, 10, 30), l2s: tuple[float, ...] = (
        1e-3, 3e-3), seed: int = 0, texts: int = 3000, clause_l2: float = 1e-3) -> list[dict]:
    """Leave one hand-written training set out: for each (weight, text_l2), train on the
    generated texts and the other sets, score on the one left out (the test split is not
    touched); one row per setting, with the scores per left-out set and their mean."""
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
                    np.concatenate([_labels(sets[n]) for n in others]), weight, l2)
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


def scored_reader(seed: int = 0, texts: int = 3000, handwritten_weight: int = 30
                  ) -> tuple[dict[str, np.ndarray], dict]:
    """(weights, record) of :func:`train_reader`, the record with the trained reader's scores
    on every hand-written training set (a check of the fit) and on the test split (the score)."""
    from avmc.llm.corpus import HANDWRITTEN, TEST, load

    weights, record = train_reader(seed, texts, handwritten_weight=handwritten_weight)
    reader = TaskReader(weights)
    for texts_name, pairs in HANDWRITTEN:
        record[f"train_{texts_name}"] = reader_scores(reader, load(texts_name), load(pairs))
    record["test"] = reader_scores(reader, load(TEST[0]), load(TEST[1]))
    return weights, record
