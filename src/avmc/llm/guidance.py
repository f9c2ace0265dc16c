"""Guidance: what the advisor returns (labels, weights, predicate thresholds, gain priors).

An answer is data, never code. :func:`guidance_from_answer` checks its structure (a violation is
an error, so the caller retries) and clamps every number into hard bounds, logging each clamp;
gain priors are intersected with the environment's gain box, so nothing can widen it.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from avmc.evaluation.records import clip

__all__ = ["clamp_guidance", "extract_json", "GAIN_PRIOR_NAMES", "GainPriors", "Guidance",
           "guidance_from_answer", "guidance_from_file", "guidance_json_schema", "GuidanceError",
           "LABELS", "RATIONALE_MAX_CHARS", "THRESHOLD_BOUNDS", "Thresholds", "WEIGHT_BOUNDS"]

Label = Literal["rigid", "unsafe", "inefficient"]
LABELS: tuple[Label, ...] = ("rigid", "unsafe", "inefficient")
# lambda per step; the eq. 9 reward is about -0.1 to -1 per step, so 0.5 is already dominant
WEIGHT_BOUNDS = (0.0, 0.5)
THRESHOLD_BOUNDS = {
    "stiffness_n_per_m": (20.0, 1500.0),  # rigid: Kp_E >= K*
    "speed_m_s": (0.05, 3.0),  # rigid: |v_E| >= v* within the success radius (ringing)
    "force_n": (1.0, 200.0),  # unsafe: F_rep >= F*
    "time_s": (0.0, 2.5),  # inefficient: error >= 0.12 m at t >= t*
}
GAIN_PRIOR_NAMES = ("stiffness_n_per_m", "damping_n_s_per_m")
RATIONALE_MAX_CHARS = 600


class GuidanceError(ValueError):
    """An answer that is not a Guidance (malformed JSON or a schema violation)."""


class Thresholds(BaseModel):
    """Thresholds of the fixed step-level predicates that ground the labels (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    stiffness_n_per_m: float = 800.0
    speed_m_s: float = 0.5
    force_n: float = 20.0
    time_s: float = 0.5


class GainPriors(BaseModel):
    """Optional narrower ranges [low, high] of the node gains; they can only narrow the box."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    stiffness_n_per_m: tuple[float, float] | None = None
    damping_n_s_per_m: tuple[float, float] | None = None


class Guidance(BaseModel):
    """The advisor's answer for one stage (the fields are documented in docs/advisor.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    labels: dict[Label, bool] = Field(default_factory=lambda: dict.fromkeys(LABELS, False))
    weights: dict[Label, float] = Field(default_factory=lambda: dict.fromkeys(LABELS, 0.0))
    thresholds: Thresholds = Thresholds()
    gain_priors: GainPriors = GainPriors()
    rationale: str = ""
    # the task's priorities the weights were scaled by, and where they came from: "task" (read
    # from the text), "user" (--priority), "neutral" (the reader was unsure: equal), "llm"
    priorities: dict[Literal["safety", "compliance", "efficiency"],
                     Annotated[float, Field(ge=0.0, le=1.0)]] | None = None
    priority_source: Literal["task", "user", "neutral", "llm"] | None = None

    def present(self) -> list[Label]:
        return [label for label in LABELS if self.labels.get(label, False)]


def guidance_json_schema() -> dict:
    """The JSON Schema of :class:`Guidance`, for structured outputs."""
    return Guidance.model_json_schema()


def _clamp(value: float, bounds: tuple[float, float], name: str, notes: list[str]) -> float:
    if not math.isfinite(value):
        raise GuidanceError(f"{name} must be a finite number, got {value!r}")
    low, high = bounds
    clamped = min(max(value, low), high)
    if clamped != value:
        notes.append(f"{name} {value!r} clamped to {clamped!r} (bounds {low}..{high})")
    return clamped


def clamp_guidance(
    guidance: Guidance, gain_limits: dict[str, tuple[float, float]]
) -> tuple[Guidance, list[str]]:
    """Guidance with every number in bounds and priors within ``gain_limits``; and the notes."""
    notes: list[str] = []
    weights = {label: _clamp(float(guidance.weights.get(label, 0.0)), WEIGHT_BOUNDS,
                             f"weights.{label}", notes) for label in LABELS}
    labels = {label: bool(guidance.labels.get(label, False)) for label in LABELS}
    thresholds = Thresholds(**{
        name: _clamp(float(getattr(guidance.thresholds, name)), bounds, f"thresholds.{name}",
                     notes)
        for name, bounds in THRESHOLD_BOUNDS.items()
    })
    priors: dict[str, tuple[float, float] | None] = {}
    for name in GAIN_PRIOR_NAMES:
        prior = getattr(guidance.gain_priors, name)
        if prior is None:
            priors[name] = None
            continue
        if not all(math.isfinite(v) for v in prior):
            raise GuidanceError(f"gain_priors.{name} must be finite, got {list(prior)}")
        limit_low, limit_high = gain_limits[name]
        low, high = max(prior[0], limit_low), min(prior[1], limit_high)
        if (low, high) != tuple(prior):
            notes.append(f"gain_priors.{name} {list(prior)} narrowed to the hard limits "
                         f"[{low}, {high}]")
        if not low < high:
            notes.append(f"gain_priors.{name} dropped: empty within [{limit_low}, {limit_high}]")
            priors[name] = None
        else:
            priors[name] = (low, high)
    rationale = guidance.rationale
    if len(rationale) > RATIONALE_MAX_CHARS:
        rationale = rationale[:RATIONALE_MAX_CHARS]
        notes.append(f"rationale cut to {RATIONALE_MAX_CHARS} characters")
    clamped = Guidance(labels=labels, weights=weights, thresholds=thresholds,
                       gain_priors=GainPriors(**priors), rationale=rationale,
                       priorities=guidance.priorities, priority_source=guidance.priority_source)
    return clamped, notes


# an answer is a Guidance of a few hundred characters and a rationale: more is not one, and is
# not parsed (1.2 M characters of "{" took minutes to search)
MAX_ANSWER_CHARS = 100_000
MAX_JSON_STARTS = 1_000  # the "{" an object is looked for at


def extract_json(text: str) -> Any:
    """The first JSON object in ``text`` (plain, fenced in ``` or surrounded by prose);
    GuidanceError for an answer too long, too deeply nested, or holding none."""
    if text is None or not text.strip():
        raise GuidanceError("empty answer")
    if len(text) > MAX_ANSWER_CHARS:
        raise GuidanceError(f"an answer of {len(text)} characters, more than "
                            f"{MAX_ANSWER_CHARS}: not a Guidance")
    decoder = json.JSONDecoder()
    starts = (i for i, ch in enumerate(text) if ch == "{")
    for _, start in zip(range(MAX_JSON_STARTS), starts, strict=False):
        try:
            value, _ = decoder.raw_decode(text, start)
        except RecursionError:
            raise GuidanceError("the answer's JSON is nested too deeply") from None
        except ValueError:  # not JSON here, or an integer of more than 4300 digits
            continue
        if isinstance(value, dict):
            return value
    raise GuidanceError(f"no JSON object in the answer: {clip(text, 80)!r}")


# An answer must state these itself: "{}" or a refusal with an empty object is not an
# all-clear Guidance.
REQUIRED_ANSWER_FIELDS = ("labels", "weights", "thresholds")


def guidance_from_answer(
    text: str, gain_limits: dict[str, tuple[float, float]]
) -> tuple[Guidance, list[str]]:
    """Parse, validate and clamp a model's answer; GuidanceError if it is not a Guidance
    (every field of REQUIRED_ANSWER_FIELDS given, every label named in ``labels``). What a
    model returns cannot claim to be the user's: its priorities are the model's ("llm"),
    normalised to sum to 1."""
    guidance, notes = _validated(extract_json(text), gain_limits)
    if guidance.priority_source not in (None, "llm"):
        notes.append(f"priority_source {guidance.priority_source!r} of the answer read as "
                     f"'llm' (a model's answer is not the user's)")
    return _with_priorities(guidance, "llm", notes)


def guidance_from_file(
    text: str, gain_limits: dict[str, tuple[float, float]]
) -> tuple[Guidance, list[str]]:
    """The Guidance of a file (``--guidance``, what ``avmc advise --json`` writes): exactly
    one JSON object, nothing around it (a UTF-8 byte-order mark allowed), validated and
    clamped as an answer is; its priorities normalised, their source kept."""
    try:
        data = json.loads(text.removeprefix("\ufeff"))
    except RecursionError:
        raise GuidanceError("its JSON is nested too deeply") from None
    except ValueError as err:  # prose around the object, two objects, an integer too long
        raise GuidanceError(f"not one JSON object ({str(err).split(';')[0]})") from None
    if not isinstance(data, dict):
        raise GuidanceError(f"it holds a JSON {type(data).__name__}, not one object")
    guidance, notes = _validated(data, gain_limits)
    return _with_priorities(guidance, guidance.priority_source, notes)


def _validated(data: dict, gain_limits: dict[str, tuple[float, float]]
               ) -> tuple[Guidance, list[str]]:
    missing = [f for f in REQUIRED_ANSWER_FIELDS if f not in data]
    if missing:
        raise GuidanceError(f"schema violation: the answer gives no {', '.join(missing)}")
    if not isinstance(data["labels"], dict) or set(data["labels"]) != set(LABELS):
        raise GuidanceError(clip(f"schema violation at labels: name each of "
                                 f"{', '.join(LABELS)}, got {data['labels']!r}", 200))
    try:
        guidance = Guidance.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "answer"
        raise GuidanceError(f"schema violation at {where}: {first['msg']}") from None
    guidance, notes = clamp_guidance(guidance, gain_limits)
    given = data["thresholds"] if isinstance(data["thresholds"], dict) else {}
    notes += [f"thresholds.{name} not given: the default {getattr(Thresholds(), name):g}"
              for name in THRESHOLD_BOUNDS if name not in given]
    return guidance, notes


def _with_priorities(guidance: Guidance, source: str | None, notes: list[str]
                     ) -> tuple[Guidance, list[str]]:
    """``guidance`` with its priorities summing to 1 (a note where they did not; none where
    they sum to 0) and ``source`` as their source (None without priorities)."""
    priorities = guidance.priorities
    if priorities is not None:
        total = sum(priorities.values())
        if total <= 0.0:
            notes.append("priorities dropped: they sum to 0")
            priorities = None
        elif abs(total - 1.0) > 1e-6:
            notes.append(f"priorities normalised: they summed to {total:g}")
            priorities = {k: v / total for k, v in priorities.items()}
    source = source if priorities is not None else None
    return guidance.model_copy(update={"priorities": priorities, "priority_source": source}), notes
