"""The LLM advisor: Guidance parsing, shaping, the offline encoder, the openai backend against a
local chat-completions server, records and cache, and a tiny 3-stage refinement."""

import contextlib
import json
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from avmc.cli import main
from avmc.envs.reach import ReachEnv
from avmc.evaluation.records import write_json
from avmc.llm.advisors import OfflineAdvisor, OpenAIAdvisor, make_advisor
from avmc.llm.guidance import (
    LABELS,
    Guidance,
    GuidanceError,
    Thresholds,
    guidance_from_answer,
    guidance_json_schema,
)
from avmc.llm.reader import load_reader
from avmc.llm.shaping import (
    ShapedReward,
    gain_limits,
    predicates,
    prior_action_bounds,
    shaping_penalty,
)
from avmc.robot.scenario import sample_scenarios
from tests.reader_splits import load_split

LIMITS = {"stiffness_n_per_m": (20.0, 1500.0), "damping_n_s_per_m": (2.0, 120.0)}
KEY = "sk-test-7f3a9c-DO-NOT-WRITE"
GOOD = {
    "labels": {"rigid": False, "unsafe": True, "inefficient": True},
    "weights": {"rigid": 0.0, "unsafe": 0.2, "inefficient": 0.05},
    "thresholds": {"stiffness_n_per_m": 900.0, "speed_m_s": 0.4, "force_n": 15.0, "time_s": 0.4},
    "gain_priors": {"stiffness_n_per_m": [50.0, 600.0], "damping_n_s_per_m": None},
    "rationale": "presses on the obstacle",
}


# ----------------------------------------------------------------------------- a local server
class ChatServer:
    """An OpenAI-compatible /v1/chat/completions endpoint that plays scripted replies.

    A reply is (status, content) with content a string (the assistant's message), None (an empty
    message), or a dict with "refusal", "body" (raw JSON body) or "sleep_s".
    """

    def __init__(self, replies):
        self.replies = list(replies)
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                length = int(self.headers.get("content-length", 0))
                server.requests.append({"path": self.path, "headers": dict(self.headers),
                                        "body": json.loads(self.rfile.read(length))})
                status, content = server.replies.pop(0) if server.replies else (500, "gone")
                if isinstance(content, dict) and "sleep_s" in content:
                    time.sleep(content["sleep_s"])
                    status, content = 200, json.dumps(GOOD)
                if status != 200:
                    body = {"error": {"message": content, "type": "server_error"}}
                elif isinstance(content, dict) and "body" in content:
                    body = content["body"]
                else:
                    message = {"role": "assistant", "content": content}
                    if isinstance(content, dict) and "refusal" in content:
                        message = {"role": "assistant", "content": None,
                                   "refusal": content["refusal"]}
                    body = {"id": "c1", "object": "chat.completion", "created": 0,
                            "model": "scripted", "choices": [{"index": 0, "message": message,
                                                              "finish_reason": "stop"}],
                            "usage": {"prompt_tokens": 321, "completion_tokens": 54,
                                      "total_tokens": 375}}
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", str(len(data)))
                self.send_header("retry-after-ms", "10")
                self.end_headers()
                with contextlib.suppress(BrokenPipeError):  # the client gave up waiting
                    self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02},
                         daemon=True).start()  # shutdown() waits for one poll

    def close(self):
        self.httpd.shutdown()


@pytest.fixture
def chat(monkeypatch, tmp_path):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    servers = []

    def start(*replies, **settings):
        server = ChatServer(replies)
        servers.append(server)
        advisor = OpenAIAdvisor(LIMITS, model="scripted", base_url=server.url,
                                cache_dir=tmp_path / "cache", **settings)
        return server, advisor

    yield start
    for server in servers:
        server.close()


TASK = "Reach the target next to the obstacle."


def test_good_answer_end_to_end_then_cache_hit(chat, tmp_path):
    server, advisor = chat((200, json.dumps(GOOD)))
    call = advisor.advise(TASK, None, 1)
    assert not call.fallback and not call.cache_hit and call.attempts == 1
    assert call.parsed() == Guidance(**GOOD)
    assert (call.prompt_tokens, call.completion_tokens) == (321, 54)
    request = server.requests[0]
    assert request["path"] == "/v1/chat/completions"
    assert request["body"]["temperature"] == 0.1 and request["body"]["max_tokens"] == 300
    assert request["body"]["response_format"]["type"] == "json_schema"
    headers = {k.lower(): v for k, v in request["headers"].items()}
    assert headers["authorization"] == f"Bearer {KEY}"
    # the same call again: answered from the cache, no request, same Guidance
    again = advisor.advise(TASK, None, 1)
    assert again.cache_hit and len(server.requests) == 1
    assert again.parsed() == call.parsed()
    # the key is in no file written
    call.save(tmp_path / "run" / "llm" / "stage-1.json")
    for path in tmp_path.rglob("*"):
        if path.is_file():
            assert KEY not in path.read_text(errors="ignore"), path


def test_answer_in_prose_and_fences_is_extracted(chat):
    _, advisor = chat((200, "Here you go:\n```json\n" + json.dumps(GOOD) + "\n```\nGood luck."))
    assert advisor.advise(TASK, None, 1).parsed() == Guidance(**GOOD)


@pytest.mark.parametrize("bad", [
    "not json at all",
    json.dumps({**GOOD, "labels": {"sloppy": True}}),  # unknown label
    json.dumps({**GOOD, "thresholds": {"force_n": "high"}}),  # wrong type
    json.dumps({**GOOD, "exec": "import os"}),  # unknown field
    None,  # empty message
    {"refusal": "I can't help with that."},
])
def test_faulty_answers_are_retried(chat, bad):
    server, advisor = chat((200, bad), (200, json.dumps(GOOD)))
    call = advisor.advise(TASK, None, 1)
    assert call.attempts == 2 and not call.fallback and len(call.errors) == 1
    assert call.parsed() == Guidance(**GOOD)


@pytest.mark.parametrize("bad", [
    '{"labels":' * 9000 + "1" + "}" * 9000,  # nested past the parser's recursion limit
    '{"labels":' * 100_000,  # and too long
    '{"labels": ' + "7" * 5000 + "}",  # an integer of more digits than Python converts
    "{" * 1_200_000,  # took minutes to search for an object
])
def test_a_pathological_answer_is_a_fault_bounded_in_time(chat, bad):
    import time

    server, advisor = chat((200, bad), (200, json.dumps(GOOD)))
    start = time.monotonic()
    call = advisor.advise(TASK, None, 1)
    assert time.monotonic() - start < 10
    assert call.attempts == 2 and not call.fallback and len(call.errors) == 1
    assert call.parsed() == Guidance(**GOOD)


@pytest.mark.slow
def test_persistent_faults_fall_back_to_the_offline_advisor(chat):
    server, advisor = chat(*[(200, "{broken")] * 3)
    call = advisor.advise(TASK, None, 1)
    assert call.fallback and call.backend == "openai" and len(call.errors) == 3
    assert len(server.requests) == 3
    offline = OfflineAdvisor(LIMITS).advise(TASK, None, 1)
    assert call.parsed() == offline.parsed()


@pytest.mark.parametrize("status", [429, 500, 503])
def test_http_errors_are_retried_with_backoff(chat, status):
    server, advisor = chat((status, "busy"), (200, json.dumps(GOOD)), http_retries=2)
    call = advisor.advise(TASK, None, 1)
    assert not call.fallback and call.parsed() == Guidance(**GOOD)
    assert len(server.requests) == 2


def test_timeouts_fall_back(chat):
    server, advisor = chat((200, {"sleep_s": 1.0}), (200, {"sleep_s": 1.0}), timeout_s=0.3,
                           http_retries=0,
                           attempts=2)
    call = advisor.advise(TASK, None, 1)
    assert call.fallback and all("Timeout" in e for e in call.errors)


def test_endpoint_without_structured_output_is_parsed_tolerantly(chat):
    server, advisor = chat((400, "response_format json_schema is not supported"),
                           (200, json.dumps(GOOD)), http_retries=0)
    call = advisor.advise(TASK, None, 1)
    assert call.parsed() == Guidance(**GOOD)
    formats = [r["body"].get("response_format", {}).get("type") for r in server.requests]
    assert formats == ["json_schema", "json_object"]
    # remembered for this server: the next call starts without json_schema
    server.replies.append((200, json.dumps({**GOOD, "rationale": "again"})))
    advisor.advise("another task", None, 1)
    assert server.requests[-1]["body"]["response_format"]["type"] == "json_object"


def test_an_answer_cannot_widen_the_gain_box_or_exceed_bounds(chat):
    greedy = {**GOOD, "weights": {"rigid": 5.0, "unsafe": -1.0, "inefficient": 0.1},
              "thresholds": {**GOOD["thresholds"], "force_n": 1e6},
              "gain_priors": {"stiffness_n_per_m": [0.0, 1e6], "damping_n_s_per_m": [300, 400]}}
    _, advisor = chat((200, json.dumps(greedy)))
    call = advisor.advise(TASK, None, 1)
    g = call.parsed()
    assert g.weights["rigid"] == 0.5 and g.weights["unsafe"] == 0.0
    assert g.thresholds.force_n == 200.0
    assert g.gain_priors.stiffness_n_per_m == (20.0, 1500.0)
    assert g.gain_priors.damping_n_s_per_m is None  # empty within the limits: dropped
    assert len(call.notes) >= 5 and any("narrowed" in n for n in call.notes)


def test_non_finite_numbers_are_schema_violations():
    with pytest.raises(GuidanceError, match="finite"):
        guidance_from_answer(json.dumps({**GOOD, "weights": {"unsafe": float("nan")}}), LIMITS)


def test_missing_key_fails_before_any_training(monkeypatch, tmp_path, capsys):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(ValueError, match="OPENAI_API_KEY"):
        make_advisor("openai", LIMITS)
    code = main(["refine", "--llm", "openai", "--steps", "2048", "--out", str(tmp_path / "r")])
    assert code == 2 and "OPENAI_API_KEY" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("key, why", [("true", "too short"), ("Null", "too short"),
                                      ("00000", "too short"), ("123456789", "plain word"),
                                      ("NullNullNull", "plain word"), ("sk-abcdef ", "space"),
                                      (" sk-abcdef", "space")])
def test_a_key_that_cannot_be_sent_or_redacted_is_refused_in_one_line(monkeypatch, tmp_path,
                                                                      capsys, key, why):
    monkeypatch.setenv("OPENAI_API_KEY", key)
    assert main(["advise", "--llm", "openai", "--task", "Reach it."]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "OPENAI_API_KEY" in err[0] and why in err[0], err


@pytest.mark.parametrize("key", ["true", "null", "0000", "12.5"])
def test_a_short_word_like_key_leaves_every_json_file_valid(monkeypatch, tmp_path, key):
    """Set, offline, a key like ``true`` once replaced the literal in ``"success": true`` and
    left metrics.json invalid; such a key is refused by the openai backend, never sent, and
    so never redacted out of the user's words (Reliability IV)."""
    monkeypatch.setenv("OPENAI_API_KEY", key)
    out = tmp_path / "eval"
    assert main(["eval", "--controller", "hand-tuned", "--nodes", "E", "--episodes", "2",
                 "--out", str(out)]) == 0
    for path in out.rglob("*.json"):
        json.loads(path.read_text())  # raises on a broken file
    metrics = json.loads((out / "metrics.json").read_text())
    assert "[redacted]" not in json.dumps(metrics)
    write_json(tmp_path / "s.json", {"note": f"the key {key} in a string", key: 1})
    assert json.loads((tmp_path / "s.json").read_text()) == {
        "note": f"the key {key} in a string", key: 1}


def test_a_tasks_file_line_over_the_cap_is_refused_at_once(tmp_path, capsys):
    """--task's 10 000-character cap holds for every line of --tasks-file (a 95 000-character
    line kept the reader busy for minutes)."""
    import time

    tasks = tmp_path / "tasks.txt"
    tasks.write_text("Reach the target.\n" + "never press " * 8000 + "\n")
    start = time.monotonic()
    assert main(["advise", "--tasks-file", str(tasks), "--json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "task 2 has 95999 characters" in err[0], err
    assert time.monotonic() - start < 30


def test_schema_export_names_the_fields():
    schema = guidance_json_schema()
    assert set(schema["properties"]) == {"labels", "weights", "thresholds", "gain_priors",
                                         "rationale", "priorities", "priority_source"}


# ----------------------------------------------------------------------------- offline advisor
@pytest.mark.slow  # loads sentence-transformers and torch, 4 s: keeps make test-fast under a minute
def test_numpy_encoder_is_the_sentence_transformers_model():
    """Eq. 10's encoder, written in NumPy, gives sentence-transformers' embeddings (float32
    rounding apart) on short, long (truncated at 256 tokens) and odd texts."""
    sentence_transformers = pytest.importorskip("sentence_transformers")
    from avmc.llm.encoder import MAX_TOKENS, embed, model_dir

    texts = ["Be careful near the vase.", "tgt next to glass. no contact.", "Hurry!!",
             "Ünïcödé — naïve café, 12 N max", " ".join(["keep the force low"] * 120),
             "a", "Speed matters, but safety matters more."]
    reference = sentence_transformers.SentenceTransformer(
        str(model_dir()), device="cpu", local_files_only=True)
    assert reference.max_seq_length == MAX_TOKENS
    want = reference.encode(texts, normalize_embeddings=True, show_progress_bar=False)
    got = embed(texts)
    assert got.shape == want.shape == (len(texts), 384)
    assert np.abs(got - want).max() < 1e-5
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)


def test_the_encoders_gelu_is_scipys_erf_formula_bit_for_bit():
    """The GELU with the fit's erf (a text's read, no scipy on the reading path) and with the
    dispatching one (scipy's, imported here) is 0.5 x (1 + erf(x / sqrt 2)) in float32 with
    scipy's erf, exactly, in the tails, at 0 and at the extremes."""
    from scipy.special import erf

    from avmc.llm import encoder

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0.0, 3.0, 400_000), [0.0, -0.0, 1e-30, -1e-30, 6.0, -6.0,
                                                         40.0, -40.0, 3e38, -3e38]])
    x = x.astype(np.float32).reshape(-1, 10)
    want = 0.5 * x * (1.0 + erf(x / np.float32(math.sqrt(2.0))))
    for erf_of in (encoder._erf_fit, encoder._erf):
        got = encoder._gelu(x, erf_of)
        assert got.dtype == np.float32 and got.shape == x.shape
        np.testing.assert_array_equal(got, want)


@pytest.mark.slow
def test_the_adapter_trains_through_the_numpy_encoders_forward_pass():
    """llm/adapter.py: its torch forward pass is the NumPy encoder's (no factors), the
    factors merged into the NumPy weights give the torch embedding with them, and a few steps
    of training move the adapted embeddings of two clause classes apart."""
    torch = pytest.importorskip("torch")
    from avmc.llm import adapter
    from avmc.llm.encoder import embed, load_encoder

    enc = load_encoder()
    base = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in enc.w.items()}
    texts = ["The motion should be snappy.", "The motion should be smooth.", "Hurry!!",
             "Don't touch the vase, it costs a fortune and we have no spare."]
    with torch.no_grad():
        assert np.abs(adapter.torch_embed(enc, base, {}, texts).numpy() - embed(texts)).max() < 1e-5
    fast = ["move fast", "hurry up", "be quick", "go at full speed"]
    smooth = ["move smoothly", "no wobble", "settle gently", "glide softly"]
    factors = adapter.train_adapter(enc, fast + smooth, [0] * 4 + [1] * 4, 2, seed=0,
                                    layers=1, rank=4, epochs=20, batch=4)
    assert set(factors) == {f"adapter/encoder.layer.5.{m}.{ab}" for m in adapter.ADAPTED
                            for ab in "ab"}
    # the whole-text model's: its own prefix, and the head kept
    other, head_w, head_b = adapter.train_classifier(enc, fast + smooth, [0] * 4 + [1] * 4, 2,
                                                     layers=1, rank=4, epochs=1, batch=4,
                                                     prefix="text_adapter/")
    assert {k.removeprefix("text_adapter/") for k in other} == {
        k.removeprefix("adapter/") for k in factors}
    assert head_w.shape == (2, 384) and head_b.shape == (2,)
    params = {k.removeprefix("adapter/"): torch.from_numpy(v) for k, v in factors.items()}
    with torch.no_grad():
        want = adapter.torch_embed(enc, base, params, texts).numpy()
    merged = enc.adapted(adapter.factors_in(factors))
    assert np.abs(merged.encode(texts) - want).max() < 1e-5

    def gap(z):  # cosine between the two classes' mean embeddings
        a, b = z[:4].mean(0), z[4:].mean(0)
        return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))

    adapted = merged.encode(fast + smooth)
    assert gap(adapted) < gap(embed(fast + smooth)) - 0.05  # 0.51 -> 0.43 here


def test_the_shipped_reader_carries_its_adapter():
    from avmc.llm.adapter import ADAPTED, factors_in
    from avmc.llm.encoder import embed
    from avmc.llm.reader import ADAPTER_LAYERS

    reader = load_reader()
    factors = factors_in(reader.w)
    assert len(factors) == 2 * len(ADAPTED) * ADAPTER_LAYERS
    text = ["The motion should be snappy."]
    assert np.abs(reader.embed(text) - embed(text)).max() > 1e-3  # the adapted encoder reads it


def test_the_reading_is_the_product_of_the_clause_and_the_whole_text_readings(capsys):
    """The sixteenth reader (docs/advisor.md): a second adapter and a 4-class head read the
    whole text; the reading's probabilities are the normalised product of theirs and the
    discourse reading's, and --explain prints all three. A reader without the whole-text
    model (an older reader.npz) reads by the clauses alone."""
    from avmc.cli.advice import explanation_lines
    from avmc.llm.adapter import ADAPTED, factors_in
    from avmc.llm.corpus import CLASSES
    from avmc.llm.reader import ADAPTER_LAYERS, WHOLE_TEXT_PREFIX, TaskReader

    reader = load_reader()
    assert len(factors_in(reader.w, WHOLE_TEXT_PREFIX)) == 2 * len(ADAPTED) * ADAPTER_LAYERS
    assert reader.w["text_model_w"].shape == (len(CLASSES), 384)
    texts = ["Speed would be nice, but the main thing is the vase.",
             "Hurry, the cushion can take a knock.", "Land softly, no bounce."]
    readings = reader.read_many(texts)
    for reading in readings:
        both = np.array([reading.discourse_probabilities[c] * reading.whole_text_probabilities[c]
                         for c in CLASSES])
        assert np.allclose([reading.probabilities[c] for c in CLASSES], both / both.sum())
    assert [r.label for r in readings] == ["safety", "efficiency", "compliance"]
    older = TaskReader({k: v for k, v in reader.w.items()
                        if not k.startswith(WHOLE_TEXT_PREFIX) and not k.startswith("text_model")})
    alone = older.read(texts[0])
    assert alone.whole_text_probabilities == {}
    assert alone.probabilities == pytest.approx(alone.discourse_probabilities)
    assert main(["advise", "--task", texts[0], "--json", "--explain"]) == 0
    lines = explanation_lines(json.loads(capsys.readouterr().out)["explanation"])
    assert any(line.strip().startswith("read as a whole:") for line in lines)
    assert any(line.strip().startswith("their product:") and "safety first" in line
               for line in lines)


def test_encoder_orders_priorities_sensibly():
    advisor = OfflineAdvisor(LIMITS)
    fragile = advisor.advise("the obstacle is fragile — never press on it", None, 1).parsed()
    fast = advisor.advise("reach as fast as you can, touching is fine", None, 1).parsed()
    assert (fragile.weights["unsafe"] / fragile.weights["inefficient"]
            > 2 * fast.weights["unsafe"] / fast.weights["inefficient"])
    assert fragile.thresholds.force_n < fast.thresholds.force_n  # a fragile obstacle: lower F*
    safety = load_reader().read("the obstacle is fragile — never press on it")
    assert safety.label == "safety" and not safety.unsure


def test_offline_rules_follow_the_feedback():
    from avmc.llm.feedback import Feedback

    advisor = OfflineAdvisor(LIMITS)
    first = advisor.advise(TASK, None, 1).parsed()
    # well inside every threshold: a label on before is held down to a quarter of it
    calm = {"final_error_m": 0.03, "reach_time_s": 0.1, "success_rate": 1.0, "peak_force_n": 1.0,
            "oscillation_count": 1.0, "overshoot_m": 0.0, "return": -60.0,
            "kp_e_mean_n_per_m": 200.0, "rate_rigid": 0.0, "rate_unsafe": 0.0,
            "rate_inefficient": 0.0}
    g = advisor.advise(TASK, Feedback(1, {}, calm, previous=first), 2).parsed()
    assert g.present() == []
    pressing = {**calm, "peak_force_n": 80.0, "rate_unsafe": 0.1}
    g = advisor.advise(TASK, Feedback(1, {}, pressing, previous=first), 2).parsed()
    assert g.present() == ["unsafe"]
    assert first.weights["unsafe"] * 1.1 < 0.5  # below the clamp
    assert g.weights["unsafe"] == pytest.approx(first.weights["unsafe"] * 1.1)


# ----------------------------------------------------------------------------- shaping
def test_shaping_subtracts_the_weights_of_present_labels_that_fire():
    guidance = Guidance(
        labels={"rigid": True, "unsafe": True, "inefficient": False},
        weights={"rigid": 0.1, "unsafe": 0.3, "inefficient": 0.2},
        # rigid always fires (Kp >= 20), unsafe never (F* 200 N), inefficient fires but is absent
        thresholds=Thresholds(stiffness_n_per_m=20.0, force_n=200.0, time_s=0.0))
    scenario = sample_scenarios(1, 0, "eval", ReachEnv().distribution)[0]
    plain, shaped = ReachEnv(), ShapedReward(ReachEnv(), guidance)
    plain.reset(options={"scenario": scenario})
    shaped.reset(options={"scenario": scenario})
    action = np.zeros(plain.action_space.shape, dtype=np.float32)
    for _ in range(5):
        _, r_plain, *_ = plain.step(action)
        _, r_shaped, _, _, info = shaped.step(action)
        assert r_shaped == pytest.approx(r_plain - 0.1, abs=1e-12)
        assert info["shaping_rigid"] and not info["shaping_unsafe"]
        assert info["shaping_inefficient"] and info["penalty_inefficient"] == 0.0
        assert info["penalty_rigid"] == -0.1


def test_gain_priors_narrow_what_the_controller_gets():
    guidance = Guidance(gain_priors={"stiffness_n_per_m": (100.0, 200.0)})
    env = ShapedReward(ReachEnv(), guidance)
    env.reset(seed=0)
    for a in (-1.0, 1.0):
        env.step(np.full(env.action_space.shape, a, dtype=np.float32))
        kp = env.unwrapped.last_gains.stiffness_n_per_m
        assert np.all(kp >= 100.0 - 1e-9) and np.all(kp <= 200.0 + 1e-9)
    assert gain_limits(env.unwrapped.gain_box) == LIMITS


@pytest.mark.parametrize("priors", [{}, {"stiffness_n_per_m": (50.0, 900.0)}])
def test_the_shaped_step_is_predicates_and_shaping_penalty_bit_for_bit(priors):
    """ShapedReward's step, written for speed, against the two reference functions on a
    trajectory where every label fires on some steps and not on others (actions beyond the
    box, with and without gain priors)."""
    guidance = Guidance(
        labels={"rigid": True, "unsafe": True, "inefficient": True},
        weights={"rigid": 0.1, "unsafe": 0.3, "inefficient": 0.2},
        thresholds=Thresholds(stiffness_n_per_m=300.0, speed_m_s=0.05, force_n=0.5,
                              time_s=0.2),
        gain_priors=priors)
    scenario = sample_scenarios(1, 3, "eval", ReachEnv().distribution)[0]
    plain, shaped = ReachEnv(), ShapedReward(ReachEnv(), guidance)
    plain.reset(options={"scenario": scenario})
    shaped.reset(options={"scenario": scenario})
    low, high = prior_action_bounds(guidance, plain.gain_box)
    rng = np.random.default_rng(0)
    seen = {label: set() for label in LABELS}
    for _ in range(300):
        action = rng.uniform(-1.2, 1.2, plain.action_space.shape).astype(np.float32)
        _, r_plain, *_, info_plain = plain.step(np.clip(action, low, high))
        _, r_shaped, *_, info = shaped.step(action)
        fired = predicates(float(plain.last_gains.stiffness_n_per_m[-1]),
                           float(np.linalg.norm(plain.nodes.velocity_m_s[-1])),
                           info_plain["error_m"], info_plain["force_rep_n"],
                           plain.elapsed_steps * plain.scene.timestep_s, guidance.thresholds)
        penalties = shaping_penalty(fired, guidance)
        assert r_shaped == r_plain - sum(penalties.values())  # exactly
        for label in LABELS:
            assert info[f"shaping_{label}"] is fired[label]
            assert info[f"penalty_{label}"] == -penalties[label]
            seen[label].add(fired[label])
    assert all(v == {True, False} for v in seen.values()), seen

def test_predicates():
    t = Thresholds()
    fired = predicates(900.0, 0.0, 0.3, 25.0, 0.6, t)
    assert fired == {"rigid": True, "unsafe": True, "inefficient": True}
    assert predicates(100.0, 0.6, 0.05, 0.0, 0.6, t)["rigid"]  # ringing at the target
    assert not any(predicates(100.0, 0.1, 0.05, 5.0, 0.6, t).values())
    assert set(fired) == set(LABELS)


# ----------------------------------------------------------------------------- refinement
TINY = 'n_envs = 4\nrollout_steps = 1024\nbatch_size = 256\neval_episodes = 1\n'
QUICK_START = ("--start-trials", "3", "--start-episodes", "2")  # a small shaped-optimum search


@pytest.mark.slow
def test_three_stage_refinement_with_the_offline_advisor(tmp_path, capsys):
    overrides = tmp_path / "tiny.toml"
    overrides.write_text(TINY + "[env]\nepisode_steps = 200\n")
    out = tmp_path / "refine"
    args = ["refine", *QUICK_START, "--stages", "3", "--steps", "6144", "--eval-episodes",
            "2",
            "--config-file", str(overrides), "--task", "the obstacle is fragile", "--out",
            str(out)]
    assert main(args) == 0
    record = json.loads((out / "refine.json").read_text())
    assert [s["stage"] for s in record["stages"]] == [1, 2, 3]
    assert sum(s["steps"] for s in record["stages"]) == 6144
    for stage in (1, 2, 3):
        status = json.loads((out / f"stage-{stage}" / "status.json").read_text())
        assert (status["state"], status["num_timesteps"]) == ("finished", 2048)
        assert (out / f"stage-{stage}" / "evaluation" / "traces.npz").exists()
        call = json.loads((out / "llm" / f"stage-{stage}.json").read_text())
        assert call["backend"] == "offline" and call["messages"][1]["role"] == "user"
    manifest = json.loads((out / "stage-2" / "manifest.json").read_text())
    assert manifest["warm_start"] == str(out / "stage-1")
    assert "held-out peak_force_n" in json.loads(
        (out / "llm" / "stage-2.json").read_text())["messages"][1]["content"]
    # a rerun trains nothing and gives the same guidance
    before = (out / "stage-3" / "model.zip").stat().st_mtime
    assert main(args) == 0
    assert (out / "stage-3" / "model.zip").stat().st_mtime == before
    assert json.loads((out / "refine.json").read_text())["stages"][2]["guidance"] == \
        record["stages"][2]["guidance"]
    # the advisor judges a finished stage without training
    capsys.readouterr()
    assert main(["advise", "--feedback", str(out / "stage-1"), "--episodes", "1", "--json",
                 "--explain", "--task", "the obstacle is fragile"]) == 0
    advice = json.loads(capsys.readouterr().out)
    assert "held-out peak F_rep" in advice["explanation"]["rules"]["unsafe"]


def test_advise_prints_guidance_json_with_explanation(capsys):
    assert main(["advise", "--task", "never press on the fragile obstacle", "--json",
                 "--explain"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert set(record["explanation"]["cue_priorities"]) == {"safety", "compliance", "efficiency"}
    assert Guidance(**record["guidance"]).present() == list(LABELS)


def test_prompt_templates_are_versioned_files():
    from avmc.llm import advisors

    folder = Path(advisors.__file__).parent / "prompts"
    assert (folder / f"{advisors.PROMPT_VERSION}.system.md").exists()
    assert "{feedback}" in (folder / f"{advisors.PROMPT_VERSION}.user.md").read_text()


@pytest.mark.slow
def test_refinement_with_the_openai_backend_writes_no_key(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    server = ChatServer([(200, json.dumps(GOOD))] * 3)
    try:
        overrides = tmp_path / "tiny.toml"
        overrides.write_text(TINY + "[env]\nepisode_steps = 200\n")
        out = tmp_path / "refine"
        assert main(["refine", *QUICK_START, "--stages", "3", "--steps", "3072",
                     "--eval-episodes", "1", "--config-file", str(overrides), "--llm", "openai",
                     "--llm-base-url",
                     server.url, "--llm-model", "scripted", "--out", str(out)]) == 0
    finally:
        server.close()
    assert len(server.requests) == 3  # one call per stage, never per step
    progress = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[")]
    assert any("seed 0 stage 2/3]" in line for line in progress)  # a stage is not a seed
    assert not any("seed 1" in line for line in progress)
    record = json.loads((out / "refine.json").read_text())
    assert all(s["advisor"]["backend"] == "openai" and not s["advisor"]["fallback"]
               for s in record["stages"])
    assert record["stages"][0]["guidance"] == Guidance(**GOOD).model_dump(mode="json")
    for path in tmp_path.rglob("*"):  # models, statistics, logs, records, cache: all of it
        if path.is_file():
            assert KEY.encode() not in path.read_bytes(), path


@pytest.mark.slow(weight=4)
def test_a_hanging_server_costs_at_most_the_calls_deadline(chat):
    messages: list[str] = []
    server, advisor = chat(*[(200, {"sleep_s": 5.0})] * 9, timeout_s=1.0, deadline_s=2.5,
                           attempts=3, http_retries=2, backoff_s=0.05)
    advisor.log = messages.append
    import openai  # noqa: F401 - imported, and the reader's encoder loaded, before the clock:
    load_reader().read(TASK)  # what is timed is the call's deadline, then the fallback's read
    start = time.perf_counter()
    call = advisor.advise(TASK, None, 1)
    assert time.perf_counter() - start < 4.0  # not 9 x 30 s
    assert call.fallback and any("deadline" in e for e in call.errors)
    assert messages and all("giving up in" in m for m in messages[:-1])
    assert "offline advisor answers" in messages[-1]


@pytest.mark.slow
def test_a_key_that_the_server_echoes_reaches_no_file(monkeypatch, tmp_path):
    monkeypatch.setenv("OPENAI_API_KEY", KEY)
    monkeypatch.setenv("AVMC_CACHE_DIR", str(tmp_path / "cache"))
    echo = json.dumps({**GOOD, "rationale": f"you sent Authorization: Bearer {KEY}"})
    server = ChatServer([(401, f"invalid key Bearer {KEY}"), (200, echo), (200, echo),
                         (200, echo)])
    try:
        overrides = tmp_path / "tiny.toml"
        overrides.write_text(TINY + "[env]\nepisode_steps = 200\n")
        out = tmp_path / "refine"
        assert main(["refine", *QUICK_START, "--stages", "3", "--steps", "3072",
                     "--eval-episodes", "1", "--config-file", str(overrides), "--llm", "openai",
                     "--llm-base-url",
                     server.url, "--llm-model", "scripted", "--out", str(out)]) == 0
    finally:
        server.close()
    record = json.loads((out / "refine.json").read_text())
    assert record["stages"][0]["advisor"]["fallback"]  # the 401 is not retried
    assert any("401" in e for e in record["stages"][0]["advisor"]["errors"])
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert any("[redacted]" in p.read_text(errors="ignore") for p in written)
    for path in written:
        assert KEY.encode() not in path.read_bytes(), path


@pytest.mark.slow
def test_refine_into_a_folder_of_another_refinement_is_refused(tmp_path, capsys):
    overrides = tmp_path / "tiny.toml"
    overrides.write_text(TINY + "[env]\nepisode_steps = 200\n")
    out = tmp_path / "refine"
    base = ["refine", *QUICK_START, "--steps", "3072", "--eval-episodes", "1", "--config-file",
            str(overrides), "--out", str(out)]
    assert main([*base, "--stages", "3", "--task", "reach fast"]) == 0
    capsys.readouterr()
    mtimes = {p: p.stat().st_mtime for p in out.rglob("*") if p.is_file() and p.name != ".lock"}
    for change, word in ((["--stages", "3", "--task", "never touch it"], "task"),
                         (["--stages", "2", "--task", "reach fast"], "stages"),
                         (["--stages", "3", "--task", "reach fast", "--algo", "ppo"], "algo")):
        assert main([*base, *change]) == 2
        err = capsys.readouterr().err
        assert "other settings" in err and word in err and err.count("\n") == 1
    assert {p: p.stat().st_mtime for p in out.rglob("*")
            if p.is_file() and p.name != ".lock"} == mtimes


# ----------------------------------------------------------------------------- the task reader
@pytest.mark.slow(weight=37)  # reads every hand-written set
def test_the_reader_is_accurate_on_text_it_was_not_trained_on():
    """On test3, written before an earlier reader was trained and never trained on, the shipped
    reader's largest lambda falls on the label for every text and the safety text of a pair
    has the higher safety/efficiency ratio in every pair; the sets it trains on it reads at
    0.988-1.000 (docs/advisor.md). The margins allow for another machine's float arithmetic
    moving a text or two across the confidence bar."""
    from avmc.llm.corpus import HANDWRITTEN, TEST, load
    from avmc.llm.reader import reader_scores

    reader = load_reader()
    test = reader_scores(reader, load(TEST[0]), load(TEST[1]))
    assert test["largest_lambda_on_label"] >= 0.95
    assert test["pairs_safety_ratio_higher"] >= 0.95
    for texts, pairs in HANDWRITTEN:  # what it was trained on, it reads
        fit = reader_scores(reader, load(texts), load(pairs))
        assert fit["largest_lambda_on_label"] >= 0.95, texts
        assert fit["pairs_safety_ratio_higher"] >= 0.95, texts


def test_no_test_text_is_in_the_training_material():
    from avmc.llm.corpus import TEST, handwritten_training, load, pair_texts, training_corpus

    test = {i["text"].lower() for i in load(TEST[0]) + pair_texts(load(TEST[1]))}
    trained = {i["text"].lower() for i in handwritten_training() + training_corpus(3000, 0)}
    assert len(test) == 100 and not test & trained


@pytest.mark.parametrize("asked, dismissed, cue", [
    ("Speed is what matters most.", "Speed doesn't matter.", "efficiency"),
    ("Safety is what matters most.", "Safety doesn't matter here.", "safety"),
    ("Smoothness is what matters most.", "Smoothness doesn't matter.", "compliance"),
])
def test_saying_x_does_not_matter_flips_x(asked, dismissed, cue):
    reader = load_reader()
    yes = reader.read(asked)
    no = reader.read(f"{dismissed} Reach the target.")
    assert yes.label == cue and not yes.unsure
    assert no.priorities[cue] < 0.5 * yes.priorities[cue]
    assert no.unsure or max(no.priorities, key=no.priorities.get) != cue


def test_the_priority_override_wins_over_the_text():
    advisor = OfflineAdvisor(LIMITS, priority={"safety": 0.0, "compliance": 0.0,
                                               "efficiency": 1.0})
    guidance = advisor.advise("The vase next to the target is fragile; never touch it.", None,
                              1).parsed()
    assert guidance.priority_source == "user" and guidance.priorities["efficiency"] == 1.0
    assert guidance.weights["inefficient"] > guidance.weights["unsafe"]
    assert "--priority" in guidance.rationale


def test_an_unsure_reading_gives_equal_priorities_and_says_so():
    call = OfflineAdvisor(LIMITS).advise("Reach the target.", None, 1)
    guidance = call.parsed()
    assert guidance.priority_source == "neutral"
    assert len(set(guidance.weights.values())) == 1  # equal lambdas
    assert call.explanation["reading"]["unsure"] and "equal priorities" in guidance.rationale


def test_batch_mode_prints_one_guidance_per_line(tmp_path, capsys):
    tasks = ["Never press on the glass.", "Reach the target.", "Hurry, touching the pad is fine."]
    path = tmp_path / "tasks.txt"
    path.write_text("\n".join(tasks) + "\n\n")
    assert main(["advise", "--tasks-file", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [json.loads(line)["task"] for line in lines] == tasks
    assert json.loads(lines[0])["priorities"]["safety"] > 0.5
    assert main(["advise", "--tasks-file", str(tmp_path / "missing.txt")]) == 2


# ----------------------------------------------------------------------------- local servers
LLAMA_CPP_500 = (500, 'Either "json_schema" or "grammar" can be specified, but not both')


def test_a_llama_cpp_server_that_answers_500_to_json_schema(chat):
    server, advisor = chat(LLAMA_CPP_500, (200, json.dumps(GOOD)))
    call = advisor.advise(TASK, None, 1)
    assert not call.fallback and call.parsed() == Guidance(**GOOD)
    assert [r["body"].get("response_format", {}).get("type") for r in server.requests] == \
        ["json_schema", "json_object"]
    assert call.attempts == 1  # the format failed, not the answer


def test_an_ollama_like_server_that_ignores_the_format(chat):
    prose = "Sure! Based on the feedback, here is my guidance:\n" + json.dumps(GOOD) + "\nBye."
    _, advisor = chat((200, prose))
    assert advisor.advise(TASK, None, 1).parsed() == Guidance(**GOOD)


def test_a_vllm_like_server_with_guided_json(chat):
    server, advisor = chat((200, json.dumps(GOOD)))
    assert advisor.advise(TASK, None, 1).parsed() == Guidance(**GOOD)
    assert server.requests[0]["body"]["response_format"]["json_schema"]["name"] == "guidance"


def test_the_classify_protocol_maps_a_one_word_answer_to_a_guidance(chat):
    from avmc.llm.feedback import Feedback

    answer = {"priority": "safety", "labels": {"rigid": False, "unsafe": True,
                                               "inefficient": False}}
    server, advisor = chat((200, json.dumps(answer)), (200, "the priority is speed"),
                           (200, json.dumps({**answer, "priority": "efficiency"})),
                           protocol="classify")
    stage_one = advisor.advise(TASK, None, 1).parsed()
    assert stage_one.priority_source == "llm" and stage_one.priorities["safety"] == 0.6
    assert stage_one.weights["unsafe"] > stage_one.weights["inefficient"]
    schema = server.requests[0]["body"]["response_format"]["json_schema"]
    assert schema["name"] == "classify"
    assert "balanced" in schema["schema"]["properties"]["priority"]["enum"]
    feedback = Feedback(1, {}, {"peak_force_n": 40.0, "kp_e_mean_n_per_m": 100.0,
                                "oscillation_count": 0.0, "overshoot_m": 0.0,
                                "reach_time_s": 0.2, "success_rate": 1.0})
    later = advisor.advise("another task", feedback, 2)  # a prose answer is retried
    assert later.attempts == 2 and later.parsed().labels == answer["labels"]
    assert later.parsed().priorities["efficiency"] == 0.6


def test_the_outside_style_split_is_labelled_and_never_trained_on():
    from avmc.llm.corpus import (
        OUTSIDE,
        PRIORITIES,
        clause_corpus,
        handwritten_training,
        training_corpus,
    )

    texts, pairs = load_split(OUTSIDE[0]), load_split(OUTSIDE[1])
    assert len(texts) >= 100 and len(pairs) >= 20
    assert {t["label"] for t in texts} == set(PRIORITIES)
    assert len({t["text"] for t in texts}) == len(texts)
    seen = {t["text"].lower() for t in handwritten_training() + training_corpus()
            + clause_corpus()}
    assert not seen & ({t["text"].lower() for t in texts}
                       | {p[k].lower() for p in pairs for k in p})


@pytest.mark.slow(weight=3)
def test_the_reader_on_the_outside_split_it_never_saw():
    """test17, read once by the shipped (sixteenth) reader (docs/advisor.md): the largest
    lambda on the label for 0.924 of the texts and every pair (the issue's goals, 0.90 and
    0.95), 1 of 105 unsure, three safety texts in 35 read as speed-first. The margins allow
    another machine's arithmetic to move a text or two (and a pair)."""
    from avmc.llm.corpus import OUTSIDE
    from avmc.llm.reader import reader_scores

    scores = reader_scores(load_reader(), load_split(OUTSIDE[0]), load_split(OUTSIDE[1]))
    assert scores["largest_lambda_on_label"] >= 0.90
    assert scores["pairs_safety_ratio_higher"] >= 0.95
    assert sum(row["unsure"] for row in scores["confusion"].values()) <= 10  # <= 10 %
    assert scores["confusion"]["safety"]["efficiency"] <= 5


# the splits read once by earlier readers and never trained on: (texts, pairs) bars, a text or
# two and a pair below what the shipped reader reads (test15 0.933 / 0.95, test16 0.924 / 0.90;
# the fourteenth read test15 at 0.895, the fifteenth test16 at 0.848)
EARLIER_OUTSIDE = {"test15": (0.90, 0.90), "test16": (0.90, 0.85)}


@pytest.mark.slow  # two more splits, read every make test: keeps make test-fast under a minute
@pytest.mark.parametrize("split", sorted(EARLIER_OUTSIDE))
def test_the_reader_on_the_splits_earlier_readers_read(split):
    """No earlier split below 0.90 (the issue's goal): test15 and test16, read once by the
    reader of their day, never trained on (the whole-text weight was looked at on them)."""
    from avmc.llm.reader import reader_scores

    scores = reader_scores(load_reader(), load_split(split), load_split(f"{split}_pairs"))
    text_bar, pair_bar = EARLIER_OUTSIDE[split]
    assert scores["largest_lambda_on_label"] >= text_bar
    assert scores["pairs_safety_ratio_higher"] >= pair_bar


def test_time_pressure_absent_dismisses_speed_and_an_alternative_turned_down_is_reversed():
    """The thirteenth reader's fix ("No deadline today." had been read as a speed request, and
    it turned a safety-first text speed-first) and the fourteenth's "Instead of X, Y"."""
    reader = load_reader()
    for text in ("No deadline today.", "No hurry today.", "The deadline is not today."):
        assert reader.read(text).clauses[0]["read_as"] == "efficiency-", text
    assert reader.read("The deadline is today.").label == "efficiency"
    scarf = reader.read("Our intern's hand-knitted scarf is draped over the obstacle; she'd be "
                        "heartbroken if it snagged. No deadline today.")
    assert scarf.label == "safety" and not scarf.unsure
    turned = reader.read("Instead of rushing, tiptoe past the aquarium.")
    assert turned.label == "safety" and "rather than: turned down" in turned.clauses[0]["markers"]


@pytest.mark.xfail(strict=True, reason="known failure of the sixteenth reader: its whole-text "
                   "model reads a lone 'No deadline today.' as a speed request (0.83) where the "
                   "clause reads it as a dismissal; docs/advisor.md")
def test_a_lone_time_dismissal_is_not_read_as_a_speed_request():
    reader = load_reader()
    for text in ("No deadline today.", "No hurry today.", "The deadline is not today."):
        reading = reader.read(text)
        assert reading.unsure or reading.label != "efficiency", text


@pytest.mark.slow(weight=3)
def test_advise_into_a_closed_pipe_stops_quietly():
    """`avmc advise ... | head -c 20`: when the reader of stdout has gone, no traceback, and
    the status a shell gives a tool stopped by a closed pipe (128 + SIGPIPE)."""
    import subprocess
    import sys

    code = ("import os, sys; r, w = os.pipe(); os.close(r); os.dup2(w, 1); "
            "from avmc.cli import main; sys.exit(main(['advise', '--task', "
            "'keep away from the vase', '--llm', 'offline', '--explain']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 141, done.stderr
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr


@pytest.mark.slow(weight=3)
def test_advise_json_cold_prints_only_the_guidance_without_torch():
    """A cold `avmc advise --json`: the Guidance alone on stdout, nothing on stderr (no
    progress bar), and neither torch, transformers nor scipy.special imported (the reason it
    takes ~1 s)."""
    import subprocess
    import sys

    code = ("import sys; from avmc.cli import main; code = main(['advise', '--task', "
            "'keep away from the vase', '--llm', 'offline', '--json']); "
            "print(sorted(m for m in ('torch', 'transformers', 'sentence_transformers', "
            "'scipy.special') "
            "if m in sys.modules), file=sys.stderr); sys.exit(code)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stderr.strip() == "[]"
    guidance = json.loads(done.stdout)
    assert guidance["priorities"]["safety"] == max(guidance["priorities"].values())
