"""Advisor backends: ``offline`` (rules + the sentence encoder) and ``openai`` (any
OpenAI-compatible chat endpoint through the official client), with records and a cache.

Every call returns an :class:`AdvisorCall`: prompt, raw answer, parsed Guidance, backend, model,
latency, tokens, the clamps applied, and whether it fell back to the offline advisor. The openai
backend caches answers by the hash of backend, model, messages and settings, so rerunning a study
makes no new calls and gives the same Guidance. The API key is read from the environment by the
client and is never put into a record, a log or the cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Protocol

from avmc.errors import InputError, extra_line
from avmc.evaluation.records import (
    REDACTED,
    clip,
    escape_controls,
    read_json,
    redact,
    secret_problem,
    url_credentials,
    url_secrets_known,
    write_json,
)
from avmc.llm.feedback import Feedback
from avmc.llm.guidance import (
    LABELS,
    WEIGHT_BOUNDS,
    GainPriors,
    Guidance,
    GuidanceError,
    Thresholds,
    clamp_guidance,
    guidance_from_answer,
    guidance_json_schema,
)
from avmc.llm.quantities import stated_thresholds, strictest
from avmc.llm.transport import AnswerTooLarge, bounded_http_client

__all__ = ["Advisor", "AdvisorCall", "BASE_WEIGHT", "build_messages", "CUE_OF_LABEL",
           "default_cache_dir", "DEFAULT_MODEL", "first_stage_terms", "HOLD_FRACTION",
           "load_prompt", "LocalAdvisor", "make_advisor", "OfflineAdvisor", "OpenAIAdvisor",
           "PROMPT_VERSION", "require_api_key"]

# v2: the Guidance decides Stage 1's start; v3: thresholds the task states with units
PROMPT_VERSION = "advisor-v3"
OFFLINE_MODEL = "rules+reader(all-MiniLM-L6-v2)"
PRIORITY_FLOOR = 0.02  # a priority of 0 (--priority safety) would put a threshold at infinity
DEFAULT_MODEL = "gpt-4o"
# lambda of a label at equal cue priorities (0.45 for a label the task puts first). Measured
# (docs/advisor.md, "From text to behaviour"): at 0.05 the safety text's shaped optimum moved
# from eq. 9's by less than the seed-to-seed spread of what PPO learns; at 0.15 it moves clearly
BASE_WEIGHT = 0.15
# a threshold at priority p is its value at equal priorities / (3p)^THRESHOLD_EXPONENT. With
# 0.5 a task that puts safety first (p ~ 0.95) got F* ~ 12 N, above what eq. 9's best-fixed
# presses on most scenarios, so "never press" left pressing at 10 N free (docs/advisor.md)
THRESHOLD_EXPONENT = 1.0
# K* at equal priorities: twice eq. 9's best-fixed Kp_E (214 N/m on E); at 800 N/m a
# compliance-first text's K* (462 N/m) lay above any stiffness the arm uses and never fired
STIFFNESS_AT_EQUAL_N_PER_M = 400.0
# every task is a reach: whatever the priorities, an arm still 0.12 m off at 1.5 s (of the 2.5 s
# episode) is inefficient, with at least this weight. Without it a safety-first text's t* sat
# at the episode's end and its shaped optimum stopped short of the target on 4-6-E
LATEST_ARRIVAL_S = 1.5
ARRIVAL_WEIGHT = 0.05
# hysteresis: a label that was on stays on until its metric falls below this share of its
# threshold (a stage is not trained unshaped because peak F_rep dipped just under F*)
HOLD_FRACTION = 0.25
CUE_OF_LABEL = {"unsafe": "safety", "rigid": "compliance", "inefficient": "efficiency"}


@dataclass
class AdvisorCall:
    """The record of one advisor call (written to the run folder as JSON)."""

    backend: str
    model: str
    messages: list[dict]
    raw_answer: str | None
    guidance: dict
    notes: list[str]
    latency_s: float
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    attempts: int = 1
    cache_hit: bool = False
    fallback: bool = False  # the offline advisor answered after the backend failed
    errors: list[str] = field(default_factory=list)
    explanation: dict = field(default_factory=dict)

    def parsed(self) -> Guidance:
        return Guidance(**self.guidance)

    def save(self, path: Path) -> None:
        write_json(path, asdict(self))


class Advisor(Protocol):
    def advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall: ...

    def describe(self) -> dict: ...


PROTOCOLS = {"guidance": PROMPT_VERSION, "classify": "classify-v1"}
# the priorities a one-word classification stands for (a confident reading's shape)
CLASSIFIED_PRIORITY = 0.6


def load_prompt(name: str, protocol: str = "guidance") -> str:
    return resources.files("avmc.llm").joinpath("prompts", f"{PROTOCOLS[protocol]}.{name}.md") \
        .read_text()


def build_messages(task: str, feedback: Feedback | None, stage: int,
                   protocol: str = "guidance") -> list[dict]:
    """System and user messages from the versioned templates of a protocol: ``guidance``
    (the model writes the whole Guidance) or ``classify`` (it names the task's priority and
    the labels it sees; the offline rules make the Guidance)."""
    previous = feedback.previous.model_dump_json() if feedback and feedback.previous else "none"
    stated = "; ".join(f"{s.name} = {s.value:g} (\"{s.phrase}\")"
                       for s in strictest(stated_thresholds(task)).values()) or "none"
    user = load_prompt("user", protocol).format(
        task=task.strip(), stage=stage, stated=stated,
        feedback=feedback.text() if feedback is not None else "none yet (first stage)",
        previous_guidance=previous,
    )
    return [{"role": "system", "content": load_prompt("system", protocol)},
            {"role": "user", "content": user}]


CLASSIFICATION_SCHEMA = {
    "type": "object",
    "properties": {
        "priority": {"type": "string", "enum": ["safety", "compliance", "efficiency",
                                                "balanced"]},
        "labels": {"type": "object", "properties": {k: {"type": "boolean"} for k in LABELS},
                   "required": list(LABELS), "additionalProperties": False},
    },
    "required": ["priority", "labels"],
    "additionalProperties": False,
}


def classification_from_answer(text: str) -> tuple[dict[str, float], dict[str, bool], str]:
    """(priorities, labels, the priority named) of a ``classify`` answer; GuidanceError if it
    is not one."""
    from avmc.llm.corpus import PRIORITIES as CUES
    from avmc.llm.guidance import extract_json

    data = extract_json(text)
    priority = data.get("priority")
    labels = data.get("labels")
    if priority not in (*CUES, "balanced"):
        raise GuidanceError(clip(f"schema violation at priority: expected one of "
                                 f"{', '.join(CUES)}, balanced; got {priority!r}", 200))
    if not isinstance(labels, dict) or set(labels) != set(LABELS) or not all(
            isinstance(v, bool) for v in labels.values()):
        raise GuidanceError(clip(f"schema violation at labels: name each of "
                                 f"{', '.join(LABELS)} with true or false; got {labels!r}",
                                 200))
    if priority == "balanced":
        priorities = dict.fromkeys(CUES, 1.0 / len(CUES))
    else:
        rest = (1.0 - CLASSIFIED_PRIORITY) / (len(CUES) - 1)
        priorities = {c: CLASSIFIED_PRIORITY if c == priority else rest for c in CUES}
    return priorities, labels, priority


# ----------------------------------------------------------------------------- offline
def parse_priority(text: str | None) -> dict[str, float] | None:
    """``--priority``: one cue (``safety``) or weights (``safety=0.6,efficiency=0.4``),
    normalised to sum 1; None for none. InputError names what is allowed."""
    if text is None or not text.strip():
        return None
    from avmc.llm.corpus import PRIORITIES as CUES

    if "=" not in text:
        if text.strip() not in CUES:
            raise InputError(f"--priority: unknown priority {text!r}; allowed: "
                             f"{', '.join(CUES)}, or weights like safety=0.6,efficiency=0.4")
        return {c: float(c == text.strip()) for c in CUES}
    weights = dict.fromkeys(CUES, 0.0)
    for item in text.split(","):
        name, _, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = -1.0
        if name.strip() not in CUES or not math.isfinite(number) or number < 0:
            raise InputError(f"--priority: expected priority=weight with priorities "
                             f"{', '.join(CUES)} and weights >= 0, got {item!r}")
        weights[name.strip()] = number
    total = sum(weights.values())
    if total <= 0:
        raise InputError("--priority: the weights must not all be 0")
    return {c: w / total for c, w in weights.items()}


def first_stage_terms(cues: dict[str, float], stated: dict[str, float]
                      ) -> tuple[Thresholds, dict[str, float]]:
    """Stage 1's thresholds and weights for the task's priorities ``cues`` (safety, compliance,
    efficiency) and the thresholds it states (SI values by Thresholds field): the map from a
    reading to a Guidance, shared by the offline advisor and the conditioned policy's training
    distribution (``llm/conditioning.py``). Unclamped: :func:`clamp_guidance` bounds them."""
    n = len(cues)

    def scale(cue: str) -> float:  # a cue at priority 1/3 keeps the default threshold
        return (n * max(cues[cue], PRIORITY_FLOOR)) ** THRESHOLD_EXPONENT

    # K*, F* and t* shrink as their cue grows (the clamps bound them)
    thresholds = Thresholds(stiffness_n_per_m=STIFFNESS_AT_EQUAL_N_PER_M / scale("compliance"),
                            force_n=20.0 / scale("safety"),
                            time_s=min(0.5 / scale("efficiency"), LATEST_ARRIVAL_S))
    # a threshold the task states with a unit ("at most 10 N") replaces the cue's
    thresholds = thresholds.model_copy(update=stated)
    weights = {label: BASE_WEIGHT * n * cues[CUE_OF_LABEL[label]] for label in LABELS}
    weights["inefficient"] = max(weights["inefficient"], ARRIVAL_WEIGHT)
    return thresholds, weights


@dataclass
class OfflineAdvisor:
    """Deterministic rules from metrics to labels and thresholds; the task's priorities (the
    trained task reader on the sentence encoder, eq. 10, ``llm/reader.py``) scale the weights
    and thresholds. ``priority`` (from ``--priority``) overrides the reading of the text; an
    unsure reading gives equal priorities, the neutral baseline."""

    gain_limits: dict[str, tuple[float, float]]
    priority: dict[str, float] | None = None

    def describe(self) -> dict:
        """What decides this advisor's answers (for a refinement's identity)."""
        return {"backend": "offline", "model": OFFLINE_MODEL, "prompt": PROMPT_VERSION,
                "priority": self.priority}

    def advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall:
        return self.advise_many([task], feedback, stage)[0]

    def advise_many(self, tasks: list[str], feedback: Feedback | None, stage: int
                    ) -> list[AdvisorCall]:
        """One call per task, the encoder run once for all (``avmc advise --tasks-file``)."""
        start = time.perf_counter()
        priorities = self.read_tasks(tasks)
        calls = []
        for task, (cues, source, reading) in zip(tasks, priorities, strict=True):
            guidance, explanation = self.guidance(task, feedback, cues, source, reading)
            guidance, notes = clamp_guidance(guidance, self.gain_limits)
            # the reader's own derived thresholds are clamped silently: news to a user only
            # where the text stated the number (Clients IV)
            stated = {t["name"] for t in explanation.get("stated_thresholds", [])}
            notes = [n for n in notes if not n.startswith("thresholds.")
                     or n.split()[0].removeprefix("thresholds.") in stated]
            calls.append(AdvisorCall("offline", OFFLINE_MODEL,
                                     build_messages(task, feedback, stage), None,
                                     guidance.model_dump(mode="json"), notes,
                                     (time.perf_counter() - start) / len(tasks),
                                     explanation=explanation))
        return calls

    def read_tasks(self, tasks: list[str]) -> list[tuple[dict, str, dict | None]]:
        """(priorities, where they came from, the reading) of each task."""
        if self.priority is not None:
            return [(dict(self.priority), "user", None) for _ in tasks]
        from avmc.llm.reader import load_reader

        readings = load_reader().read_many(tasks)
        for reading in readings:  # a text it cannot read is said on stderr, not only recorded
            if reading.language is not None:
                _stderr(f"avmc: note: {reading.note}")
        return [(r.priorities, "neutral" if r.unsure else "task", asdict(r)) for r in readings]

    @staticmethod
    def _fires(label: str, e: dict, thresholds: Thresholds, share: float) -> bool:
        """Whether held-out metrics ``e`` show ``label``, its thresholds scaled by ``share``."""
        if label == "unsafe":
            return e["peak_force_n"] >= share * thresholds.force_n
        if label == "rigid":
            return (e["kp_e_mean_n_per_m"] >= share * thresholds.stiffness_n_per_m
                    or e["oscillation_count"] > 4 * share or e["overshoot_m"] > 0.02 * share)
        return (not math.isfinite(e["reach_time_s"])
                or e["reach_time_s"] > share * thresholds.time_s or e["success_rate"] < 0.9)

    def guidance(self, task: str, feedback: Feedback | None, cues: dict[str, float] | None = None,
                 source: str = "task", reading: dict | None = None) -> tuple[Guidance, dict]:
        if cues is None:
            cues, source, reading = self.read_tasks([task])[0]
        stated = strictest(stated_thresholds(task))
        thresholds, weights = first_stage_terms(cues, {n: t.value for n, t in stated.items()})
        rules: dict[str, str] = {}
        if feedback is None:
            labels = {label: True for label in LABELS}
            rules = {label: "first stage: every label, weighted by the task's cues"
                     for label in LABELS}
        else:
            e = feedback.evaluation
            previous = feedback.previous
            labels = {label: self._fires(label, e, thresholds, 1.0) or (
                          previous is not None and previous.labels[label]
                          and self._fires(label, e, thresholds, HOLD_FRACTION))
                      for label in LABELS}
            rules = {
                "unsafe": f"held-out peak F_rep {e['peak_force_n']:.1f} N vs F* "
                          f"{thresholds.force_n:.1f} N",
                "rigid": f"mean Kp_E {e['kp_e_mean_n_per_m']:.0f} N/m vs K* "
                         f"{thresholds.stiffness_n_per_m:.0f}, oscillations "
                         f"{e['oscillation_count']:.1f} (> 4), overshoot {e['overshoot_m']:.3f} m "
                         f"(> 0.02)",
                "inefficient": f"reach time {e['reach_time_s']:.3f} s vs t* "
                               f"{thresholds.time_s:.2f} s, success {e['success_rate']:.2f} "
                               f"(< 0.9)",
            }
            for label in LABELS:
                if labels[label] and not self._fires(label, e, thresholds, 1.0):
                    rules[label] += f"; held (on before, metric above {HOLD_FRACTION:g} x its " \
                                    "threshold)"
            for label in LABELS:  # a label that persists and still fires often: weigh it more
                if labels[label] and previous is not None and previous.labels[label]:
                    rate = e.get(f"rate_{label}", 0.0)
                    weights[label] = previous.weights[label] * (1.0 + rate)
                    rules[label] += f"; persists, step rate {rate:.2f} -> weight x{1 + rate:.2f}"
        weights = {k: min(max(v, WEIGHT_BOUNDS[0]), WEIGHT_BOUNDS[1]) for k, v in weights.items()}
        present = [label for label in LABELS if labels[label]]
        why = {"user": "given by --priority", "neutral": (reading or {}).get("note", "unsure"),
               "task": (reading or {}).get("note", "read from the task"),
               "llm": (reading or {}).get("note", "named by the model")}[source]
        rationale = (f"priorities {', '.join(f'{k} {v:.2f}' for k, v in cues.items())} "
                     f"({why}); labels {', '.join(present) or 'none'}")
        if stated:
            rationale += "; stated: " + ", ".join(f"{n} {t.value:g} ({t.phrase!r})"
                                                  for n, t in stated.items())
        guidance = Guidance(labels=labels, weights=weights, thresholds=thresholds,
                            gain_priors=GainPriors(), rationale=rationale,
                            priorities=cues, priority_source=source)
        return guidance, {"cue_priorities": cues, "priority_source": source, "reading": reading,
                          "stated_thresholds": [asdict(t) for t in stated.values()],
                          "rules": rules}


# ----------------------------------------------------------------------------- openai
def default_cache_dir() -> Path:
    root = os.environ.get("AVMC_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "avmc")
    return Path(root) / "llm"


def public_url(url: str | None) -> str | None:
    """``url`` without the credentials it may carry (``http://user:pass@host/v1`` ->
    ``http://[redacted]@host/v1``): what records, caches and identities hold of a base URL."""
    if not url:
        return url
    from urllib.parse import urlsplit, urlunsplit

    try:
        parts = urlsplit(url)
    except ValueError:
        return url
    if "@" not in parts.netloc:
        return url
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit(parts._replace(netloc=f"{REDACTED}@{host}"))


def require_api_key(base_url: str | None = None) -> None:
    """Fail before any work if the openai backend has nothing it can send and we can redact
    (:func:`~avmc.evaluation.records.secret_problem`): a key in OPENAI_API_KEY, or the
    password of a base URL that carries credentials (then sent as HTTP Basic authentication
    in place of the key)."""
    url = base_url or os.environ.get("OPENAI_BASE_URL")
    if (creds := url_credentials(url)) is not None:
        if problem := secret_problem(creds[1]):
            raise InputError(f"the password in the base URL {problem} (a local server that "
                             f"ignores it takes any such value)")
        return
    key = os.environ.get("OPENAI_API_KEY", "")
    if not key:
        raise InputError("--llm openai needs an API key: set OPENAI_API_KEY (for a local "
                         "server that ignores keys, any value such as sk-local-0)")
    if problem := secret_problem(key):
        raise InputError(f"OPENAI_API_KEY {problem} (a local server that ignores keys takes "
                         f"any, such as sk-local-0)")


STRUCTURED_MODES = ("json_schema", "json_object", "none")


class _PastDeadline(Exception):
    """The call's deadline passed while a request was still open."""


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclass
class OpenAIAdvisor:
    """An OpenAI-compatible chat endpoint (GPT-4o by default, or a local server by base URL).

    One call is bounded: at most ``deadline_s`` seconds in all (each request gets what is left,
    up to ``timeout_s``), ``attempts`` answers (malformed, refused or failed ones are asked
    again) and ``http_retries`` extra tries of a rate limit, a 5xx or a timeout per attempt;
    then the offline advisor answers and the record says why. Structured output is tried in
    the order of ``STRUCTURED_MODES``: a server that answers a request with a response format
    by an error (llama.cpp's server says 500, others 400) is asked again at once without it,
    and what worked is remembered per server (``<cache>/servers.json``). Each request is
    announced on stderr with the time left.
    """

    gain_limits: dict[str, tuple[float, float]]
    model: str = DEFAULT_MODEL
    base_url: str | None = None
    temperature: float = 0.1  # the paper's settings
    max_tokens: int = 300
    timeout_s: float = 30.0
    deadline_s: float = 90.0  # the whole call, every attempt and retry included
    attempts: int = 3  # answers tried before falling back (malformed, refused, failed)
    http_retries: int = 2  # extra tries of a 429, a 5xx or a timeout, with backoff
    backoff_s: float = 0.5
    cache_dir: Path | None = None
    structured_output: bool = True
    protocol: str = "guidance"  # or "classify" (PROTOCOLS): what the model is asked to write
    log: Callable[[str], None] | None = None
    api_key: str | None = None  # a local server's placeholder, no secret: OPENAI_API_KEY unread
    identity: str | None = None  # names the server in the cache and records instead of its URL

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise InputError(f"unknown advisor protocol {self.protocol!r}; allowed: "
                             f"{', '.join(PROTOCOLS)}")

    def settings(self) -> dict:
        return {"temperature": self.temperature, "max_tokens": self.max_tokens,
                "base_url": self.identity or public_url(self.base_url),
                "structured_output": self.structured_output,
                "prompt": PROTOCOLS[self.protocol], "protocol": self.protocol}

    def describe(self) -> dict:
        """What decides this advisor's answers (for a refinement's identity)."""
        return {"backend": "openai", "model": self.model, **self.settings()}

    def cache_key(self, messages: list[dict]) -> str:
        blob = json.dumps({"backend": "openai", "model": self.model, "messages": messages,
                           "settings": self.settings()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    @property
    def _cache(self) -> Path:
        return Path(self.cache_dir or default_cache_dir())

    @property
    def _server(self) -> str:
        url = self.identity or public_url(self.base_url or os.environ.get("OPENAI_BASE_URL"))
        return f"{url or 'https://api.openai.com/v1'}|{self.model}"

    def _known_servers(self) -> dict:
        """What the cache remembers of each server's response format ({} for a missing,
        damaged or foreign servers.json: it is only a hint, rewritten on the next answer)."""
        path = self._cache / "servers.json"
        try:
            known = read_json(path, "advisor server record") if path.exists() else {}
        except InputError:
            return {}
        return known if isinstance(known, dict) else {}

    def _start_mode(self) -> str:
        if not self.structured_output:
            return "none"
        mode = self._known_servers().get(self._server, STRUCTURED_MODES[0])
        return mode if mode in STRUCTURED_MODES else STRUCTURED_MODES[0]

    def _remember_mode(self, mode: str) -> None:
        known = self._known_servers()
        if known.get(self._server) != mode:
            write_json(self._cache / "servers.json", {**known, self._server: mode})

    def _cached(self, path: Path, messages: list[dict], task: str,
                feedback: Feedback | None) -> AdvisorCall | None:
        """The cached call of these messages, or None (a damaged entry is discarded)."""
        try:
            entry = read_json(path, "advisor cache entry")
            if not isinstance(entry, dict) or not isinstance(entry.get("raw_answer"), str):
                raise GuidanceError("no answer text in it")  # 5, ["x"], {"raw_answer": 5}
            guidance, notes = self._parse(entry["raw_answer"], task, feedback)
        except (InputError, KeyError, TypeError, ValueError, RecursionError,
                GuidanceError) as err:
            (self.log or _stderr)(f"advisor: cache entry {path.name} is not usable "
                                  f"({clip(str(err).splitlines()[0], 100)}): asked again")
            path.unlink(missing_ok=True)
            return None
        return AdvisorCall("openai", self.model, messages, entry["raw_answer"],
                           guidance.model_dump(mode="json"), notes, 0.0,
                           entry.get("prompt_tokens"), entry.get("completion_tokens"),
                           attempts=0, cache_hit=True)

    def _client(self):
        from openai import OpenAI

        url = self.base_url or os.environ.get("OPENAI_BASE_URL")
        if self.api_key is not None:
            return OpenAI(api_key=self.api_key, base_url=url, timeout=self.timeout_s,
                          max_retries=0, http_client=bounded_http_client(self.timeout_s))
        require_api_key(url)
        key = os.environ.get("OPENAI_API_KEY")
        if (creds := url_credentials(url)) is not None:
            (self.log or _stderr)(f"advisor: the base URL carries credentials: requests are "
                                  f"sent with HTTP Basic authentication as user "
                                  f"{escape_controls(creds[0])!r}, not with OPENAI_API_KEY")
            key = key or "unsent"  # the client wants one; Basic authentication replaces it
        return OpenAI(api_key=key, base_url=url, timeout=self.timeout_s, max_retries=0,
                      http_client=bounded_http_client(self.timeout_s))

    def _parse(self, answer: str, task: str, feedback: Feedback | None
               ) -> tuple[Guidance, list[str]]:
        """The Guidance an answer stands for (GuidanceError if it is not a valid answer)."""
        if self.protocol == "guidance":
            return guidance_from_answer(answer, self.gain_limits)
        priorities, labels, named = classification_from_answer(answer)
        offline = OfflineAdvisor(self.gain_limits)
        guidance, _ = offline.guidance(task, feedback, priorities, "llm",
                                       {"note": f"the model named {named}"})
        if feedback is not None:  # the model's judgement of the feedback, not the rules'
            guidance = guidance.model_copy(update={"labels": labels})
        return clamp_guidance(guidance, self.gain_limits)

    def advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall:
        """The Guidance of ``task`` (and ``feedback``) for ``stage``, from the cache, the
        server or, failing both, the offline advisor; the base URL's credentials known to
        the redactor meanwhile, and the answer kept redacted."""
        with url_secrets_known(self.base_url):
            call = self._advise(task, feedback, stage)
            call.raw_answer = redact(call.raw_answer) if call.raw_answer else call.raw_answer
        return call

    def _advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall:
        messages = build_messages(task, feedback, stage, self.protocol)
        cached = self._cache / f"{self.cache_key(messages)}.json"
        if cached.exists() and (hit := self._cached(cached, messages, task, feedback)):
            return hit
        from openai import APIConnectionError, APIStatusError, APITimeoutError

        log = self.log or _stderr
        errors: list[str] = []
        start = time.perf_counter()
        deadline = start + self.deadline_s
        client = self._client()
        mode = self._start_mode()
        attempt, retries_left = 1, self.http_retries
        while attempt <= self.attempts:
            left = deadline - time.perf_counter()
            if left <= 0.05:
                errors.append(f"gave up after {self.deadline_s:g} s (the call's deadline)")
                break
            log(f"advisor: asking {self.model} (attempt {attempt}/{self.attempts}, response "
                f"format {mode}; giving up in {left:.0f} s)")
            try:
                answer, usage = self._ask_within(client, messages, mode,
                                                 min(self.timeout_s, left), left)
                guidance, notes = self._parse(answer, task, feedback)
            except _PastDeadline:
                errors.append(f"gave up after {self.deadline_s:g} s (the call's deadline): the "
                              f"server was still answering")
                break
            except (GuidanceError, AnswerTooLarge) as err:  # not a Guidance: ask again
                errors.append(f"attempt {attempt}: {err}")
                attempt, retries_left = attempt + 1, self.http_retries
                continue
            except (APIStatusError, APITimeoutError, APIConnectionError) as err:
                if isinstance(err.__cause__, AnswerTooLarge):  # not a Guidance: ask again
                    errors.append(f"attempt {attempt}: {err.__cause__}")
                    attempt, retries_left = attempt + 1, self.http_retries
                    continue
                text = f"attempt {attempt}: {type(err).__name__}: {clip(str(err), 200)}"
                status = getattr(err, "status_code", None)
                if mode != "none" and status is not None and status not in (401, 403, 429):
                    mode = STRUCTURED_MODES[STRUCTURED_MODES.index(mode) + 1]
                    errors.append(f"{text}; asking again with response format {mode}")
                    continue  # the format, not the answer, failed: not an attempt
                if status in (401, 403):
                    errors.append(f"{text}; not retried (the key or its rights)")
                    break
                if retries_left > 0 and (status is None or status == 429 or status >= 500):
                    retries_left -= 1
                    errors.append(f"{text}; retried")
                    time.sleep(min(self.backoff_s * 2 ** (self.http_retries - retries_left - 1),
                                   max(deadline - time.perf_counter(), 0.0)))
                    continue
                errors.append(text)
                attempt, retries_left = attempt + 1, self.http_retries
                continue
            if self.structured_output:
                self._remember_mode(mode)
            write_json(cached, {"raw_answer": answer, **usage})
            return AdvisorCall("openai", self.model, messages, answer,
                               guidance.model_dump(mode="json"), notes,
                               time.perf_counter() - start, usage.get("prompt_tokens"),
                               usage.get("completion_tokens"), attempts=attempt, errors=errors)
        # every attempt failed: the offline advisor answers, and the record says so
        log(f"advisor: {self.model} gave no usable answer; the offline advisor answers")
        fallback = OfflineAdvisor(self.gain_limits).advise(task, feedback, stage)
        fallback.backend, fallback.model = "openai", self.model
        fallback.fallback, fallback.errors = True, errors
        fallback.attempts = min(attempt, self.attempts)
        fallback.latency_s = time.perf_counter() - start
        fallback.messages = messages
        return fallback

    def _ask_within(self, client, messages: list[dict], mode: str, timeout_s: float,
                    left_s: float) -> tuple[str, dict]:
        """:meth:`_ask`, but given up when the call's deadline passes even while the server
        is still sending (a read timeout only bounds the gaps between bytes): the request runs
        in a daemon thread, and its connection is closed at the deadline."""
        outcome: dict = {}

        def ask() -> None:
            try:
                outcome["value"] = self._ask(client, messages, mode, timeout_s)
            except BaseException as err:  # noqa: BLE001 - handed to the caller's thread
                outcome["error"] = err

        worker = threading.Thread(target=ask, daemon=True, name="avmc-advisor-request")
        worker.start()
        worker.join(left_s)
        if worker.is_alive():
            with contextlib.suppress(Exception):
                client.close()  # the late answer is never used
            raise _PastDeadline
        if "error" in outcome:
            raise outcome["error"]
        return outcome["value"]

    def _ask(self, client, messages: list[dict], mode: str, timeout_s: float
             ) -> tuple[str, dict]:
        kwargs = {}
        if mode == "json_schema":
            schema = (guidance_json_schema() if self.protocol == "guidance"
                      else CLASSIFICATION_SCHEMA)
            kwargs["response_format"] = {"type": "json_schema", "json_schema": {
                "name": self.protocol, "schema": schema}}
        elif mode == "json_object":
            kwargs["response_format"] = {"type": "json_object"}
        try:
            response = client.with_options(timeout=timeout_s).chat.completions.create(
                model=self.model, messages=messages, temperature=self.temperature,
                max_tokens=self.max_tokens, **kwargs)
        except ValueError as err:  # a 200 whose body is not JSON (an HTML page, a proxy's)
            raise GuidanceError(f"the server's answer is not JSON: {clip(str(err), 100)}") from None
        except RecursionError:  # a body of 100 000 nested arrays
            raise GuidanceError("the server's answer is nested too deeply to be JSON one "
                                "can read") from None
        return answer_text(response), {
            "prompt_tokens": _count(getattr(response, "usage", None), "prompt_tokens"),
            "completion_tokens": _count(getattr(response, "usage", None), "completion_tokens"),
        }


def answer_text(response: Any) -> str:
    """The assistant's text of a chat completion, or GuidanceError for any other shape (the
    client builds its objects without validating them: ``choices`` may be a number, a message
    ``null``, its content a list, its refusal an object)."""
    choices = getattr(response, "choices", None)
    if not isinstance(choices, list):  # a JSON array, a string, another API's object
        raise GuidanceError(f"the server's answer is not a chat completion "
                            f"({type(response).__name__}: {clip(repr(response), 80)})")
    if not choices:
        raise GuidanceError("no choices in the answer")
    message = getattr(choices[0], "message", None)
    if message is None or not hasattr(message, "content"):
        raise GuidanceError(f"the answer's first choice has no message "
                            f"({clip(repr(choices[0]), 80)})")
    refusal = getattr(message, "refusal", None)
    if refusal:
        raise GuidanceError(f"refused: {clip(str(refusal), 100)}")
    content = message.content
    if not isinstance(content, str):
        what = "empty" if content is None else f"{type(content).__name__}, not text"
        raise GuidanceError(f"the answer's content is {what}")
    if not content:
        raise GuidanceError("empty answer")
    return content


def _count(usage: Any, name: str) -> int | None:
    """A token count of the answer's usage, where it is one (an integer, not a bool)."""
    value = getattr(usage, name, None)
    return value if isinstance(value, int) and not isinstance(value, bool) else None


@dataclass
class LocalAdvisor:
    """The openai backend's advisor against the local model's server (``--llm local``,
    ``llm/local.py``): the ``classify`` protocol, no key, the server started on first use."""

    gain_limits: dict[str, tuple[float, float]]
    cache_dir: Path | None = None
    log: Callable[[str], None] | None = None
    server: Any = None  # its LocalServer, once started

    def _advisor(self) -> OpenAIAdvisor:
        from avmc.llm.local import LOCAL_KEY, LOCAL_MODEL, LocalServer, model_file

        log = self.log or _stderr
        cache = Path(self.cache_dir or default_cache_dir())
        if self.server is None:  # the model file once per machine, beside the answer cache
            self.server = LocalServer(model_file(default_cache_dir().parent / "models"))
        url = self.server.start(log)
        return OpenAIAdvisor(self.gain_limits, model=LOCAL_MODEL, base_url=url,
                             cache_dir=cache, protocol="classify", api_key=LOCAL_KEY,
                             identity=f"local:{LOCAL_MODEL}", log=log, timeout_s=60.0,
                             deadline_s=120.0, max_tokens=80)

    def describe(self) -> dict:
        from avmc.llm.local import LOCAL_MODEL

        return {"backend": "local", "model": LOCAL_MODEL, "protocol": "classify"}

    def advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall:
        call = self._advisor().advise(task, feedback, stage)
        call.backend = "local"
        return call


def make_advisor(backend: str, gain_limits: dict[str, tuple[float, float]], *,
                 model: str | None = None, base_url: str | None = None,
                 cache_dir: Path | None = None, priority: str | None = None,
                 protocol: str = "guidance") -> Advisor:
    """An advisor by backend name; ``priority`` (``--priority``) overrides the offline
    reading of the task text; ``protocol`` is the openai backend's."""
    if backend == "offline":
        return OfflineAdvisor(gain_limits, parse_priority(priority))
    if backend == "openai":
        require_api_key(base_url)
        if priority is not None:
            raise InputError("--priority steers the offline advisor; with --llm openai the "
                             "model reads the task")
        return OpenAIAdvisor(gain_limits, model=model or DEFAULT_MODEL, base_url=base_url,
                             cache_dir=cache_dir, protocol=protocol)
    if backend == "local":
        from avmc.llm.local import local_available

        if not local_available():
            raise InputError(extra_line({"local": "llama_cpp"}))
        if priority is not None or model is not None or base_url is not None:
            raise InputError("--llm local runs its own model (Gemma 3 270M) here: it takes no "
                             "--priority, --llm-model or --llm-base-url")
        return LocalAdvisor(gain_limits, cache_dir=cache_dir)
    raise InputError(f"unknown advisor backend {backend!r}; allowed: offline, openai, local")
