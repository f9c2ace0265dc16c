"""Advisor backends: ``offline`` (rules + the sentence encoder) and ``openai`` (any
OpenAI-compatible chat endpoint through the official client), with records and a cache.

Every call returns an :class:`AdvisorCall`: prompt, raw answer, parsed Guidance, backend, model,
latency, tokens, the clamps applied, and whether it fell back to the offline advisor. The openai
backend caches answers by the hash of backend, model, messages and settings, so rerunning a study
makes no new calls and gives the same Guidance. The API key is read from the environment by the
client and is never put into a record, a log or the cache.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Protocol

from avmc.errors import InputError
from avmc.evaluation.records import read_json, write_json
from avmc.llm.encoder import cue_priorities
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

__all__ = ["Advisor", "AdvisorCall", "BASE_WEIGHT", "build_messages", "CUE_OF_LABEL",
           "default_cache_dir", "DEFAULT_MODEL", "load_prompt", "make_advisor", "OfflineAdvisor",
           "OpenAIAdvisor", "PROMPT_VERSION", "require_api_key"]

PROMPT_VERSION = "advisor-v1"
DEFAULT_MODEL = "gpt-4o"
BASE_WEIGHT = 0.05  # lambda of a label at equal cue priorities: ~ the error term at 0.22 m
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


def load_prompt(name: str) -> str:
    return resources.files("avmc.llm").joinpath("prompts", f"{PROMPT_VERSION}.{name}.md") \
        .read_text()


def build_messages(task: str, feedback: Feedback | None, stage: int) -> list[dict]:
    """System and user messages from the versioned templates."""
    previous = feedback.previous.model_dump_json() if feedback and feedback.previous else "none"
    user = load_prompt("user").format(
        task=task.strip(), stage=stage,
        feedback=feedback.text() if feedback is not None else "none yet (first stage)",
        previous_guidance=previous,
    )
    return [{"role": "system", "content": load_prompt("system")},
            {"role": "user", "content": user}]


# ----------------------------------------------------------------------------- offline
@dataclass
class OfflineAdvisor:
    """Deterministic rules from metrics to labels and thresholds; the task's cue priorities
    (sentence encoder, eq. 10) scale the weights and thresholds."""

    gain_limits: dict[str, tuple[float, float]]

    def describe(self) -> dict:
        """What decides this advisor's answers (for a refinement's identity)."""
        return {"backend": "offline", "model": "rules+all-MiniLM-L6-v2", "prompt": PROMPT_VERSION}

    def advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall:
        start = time.perf_counter()
        guidance, explanation = self.guidance(task, feedback)
        guidance, notes = clamp_guidance(guidance, self.gain_limits)
        return AdvisorCall("offline", "rules+all-MiniLM-L6-v2", build_messages(task, feedback,
                           stage), None, guidance.model_dump(mode="json"), notes,
                           time.perf_counter() - start, explanation=explanation)

    def guidance(self, task: str, feedback: Feedback | None) -> tuple[Guidance, dict]:
        cues = cue_priorities(task).as_dict()
        n = len(cues)
        # a cue at priority 1/3 keeps the default; K* and F* shrink as their cue grows
        thresholds = Thresholds(
            stiffness_n_per_m=800.0 / (n * cues["compliance"]) ** 0.5,
            force_n=20.0 / (n * cues["safety"]) ** 0.5,
            time_s=0.5 / (n * cues["efficiency"]) ** 0.5,
        )
        weights = {label: BASE_WEIGHT * n * cues[CUE_OF_LABEL[label]] for label in LABELS}
        rules: dict[str, str] = {}
        if feedback is None:
            labels = {label: True for label in LABELS}
            rules = {label: "first stage: every label, weighted by the task's cues"
                     for label in LABELS}
        else:
            e = feedback.evaluation
            previous = feedback.previous
            labels = {
                "unsafe": e["peak_force_n"] >= thresholds.force_n,
                "rigid": (e["kp_e_mean_n_per_m"] >= thresholds.stiffness_n_per_m
                          or e["oscillation_count"] > 4 or e["overshoot_m"] > 0.02),
                "inefficient": (not math.isfinite(e["reach_time_s"])
                                or e["reach_time_s"] > thresholds.time_s
                                or e["success_rate"] < 0.9),
            }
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
            for label in LABELS:  # a label that persists and still fires often: weigh it more
                if labels[label] and previous is not None and previous.labels[label]:
                    rate = e.get(f"rate_{label}", 0.0)
                    weights[label] = previous.weights[label] * (1.0 + rate)
                    rules[label] += f"; persists, step rate {rate:.2f} -> weight x{1 + rate:.2f}"
        weights = {k: min(max(v, WEIGHT_BOUNDS[0]), WEIGHT_BOUNDS[1]) for k, v in weights.items()}
        present = [label for label in LABELS if labels[label]]
        rationale = (f"cues {', '.join(f'{k} {v:.2f}' for k, v in cues.items())}; labels "
                     f"{', '.join(present) or 'none'}")
        guidance = Guidance(labels=labels, weights=weights, thresholds=thresholds,
                            gain_priors=GainPriors(), rationale=rationale)
        return guidance, {"cue_priorities": cues, "rules": rules}


# ----------------------------------------------------------------------------- openai
def default_cache_dir() -> Path:
    root = os.environ.get("AVMC_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "avmc")
    return Path(root) / "llm"


def require_api_key() -> None:
    """Fail before any work if the openai backend has no key to use."""
    if not os.environ.get("OPENAI_API_KEY"):
        raise InputError("--llm openai needs an API key: set OPENAI_API_KEY (for a local "
                         "server that ignores keys, any non-empty value)")


STRUCTURED_MODES = ("json_schema", "json_object", "none")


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
    log: Callable[[str], None] | None = None

    def settings(self) -> dict:
        return {"temperature": self.temperature, "max_tokens": self.max_tokens,
                "base_url": self.base_url, "structured_output": self.structured_output,
                "prompt": PROMPT_VERSION}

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
        return f"{self.base_url or 'https://api.openai.com/v1'}|{self.model}"

    def _start_mode(self) -> str:
        if not self.structured_output:
            return "none"
        path = self._cache / "servers.json"
        known = read_json(path, "advisor server record") if path.exists() else {}
        mode = known.get(self._server, STRUCTURED_MODES[0])
        return mode if mode in STRUCTURED_MODES else STRUCTURED_MODES[0]

    def _remember_mode(self, mode: str) -> None:
        path = self._cache / "servers.json"
        known = read_json(path, "advisor server record") if path.exists() else {}
        if known.get(self._server) != mode:
            write_json(path, {**known, self._server: mode})

    def _client(self):
        from openai import OpenAI

        require_api_key()
        return OpenAI(base_url=self.base_url, timeout=self.timeout_s, max_retries=0)

    def advise(self, task: str, feedback: Feedback | None, stage: int) -> AdvisorCall:
        messages = build_messages(task, feedback, stage)
        cached = self._cache / f"{self.cache_key(messages)}.json"
        if cached.exists():
            entry = read_json(cached, "advisor cache entry")
            guidance, notes = guidance_from_answer(entry["raw_answer"], self.gain_limits)
            return AdvisorCall("openai", self.model, messages, entry["raw_answer"],
                               guidance.model_dump(mode="json"), notes, 0.0,
                               entry.get("prompt_tokens"), entry.get("completion_tokens"),
                               attempts=0, cache_hit=True)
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
                answer, usage = self._ask(client, messages, mode, min(self.timeout_s, left))
                guidance, notes = guidance_from_answer(answer, self.gain_limits)
            except GuidanceError as err:
                errors.append(f"attempt {attempt}: {err}")
                attempt, retries_left = attempt + 1, self.http_retries
                continue
            except (APIStatusError, APITimeoutError, APIConnectionError) as err:
                text = f"attempt {attempt}: {type(err).__name__}: {str(err)[:200]}"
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

    def _ask(self, client, messages: list[dict], mode: str, timeout_s: float
             ) -> tuple[str, dict]:
        kwargs = {}
        if mode == "json_schema":
            kwargs["response_format"] = {"type": "json_schema", "json_schema": {
                "name": "guidance", "schema": guidance_json_schema()}}
        elif mode == "json_object":
            kwargs["response_format"] = {"type": "json_object"}
        response = client.with_options(timeout=timeout_s).chat.completions.create(
            model=self.model, messages=messages, temperature=self.temperature,
            max_tokens=self.max_tokens, **kwargs)
        if not response.choices:
            raise GuidanceError("no choices in the answer")
        message = response.choices[0].message
        if getattr(message, "refusal", None):
            raise GuidanceError(f"refused: {message.refusal[:100]}")
        if not message.content:
            raise GuidanceError("empty answer")
        usage = response.usage
        return message.content, {
            "prompt_tokens": getattr(usage, "prompt_tokens", None),
            "completion_tokens": getattr(usage, "completion_tokens", None),
        }


def make_advisor(backend: str, gain_limits: dict[str, tuple[float, float]], *,
                 model: str | None = None, base_url: str | None = None,
                 cache_dir: Path | None = None) -> Advisor:
    if backend == "offline":
        return OfflineAdvisor(gain_limits)
    if backend == "openai":
        require_api_key()
        return OpenAIAdvisor(gain_limits, model=model or DEFAULT_MODEL, base_url=base_url,
                             cache_dir=cache_dir)
    raise InputError(f"unknown advisor backend {backend!r}; allowed: offline, openai")
