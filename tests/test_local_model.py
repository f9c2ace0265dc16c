"""The local model backend (``--llm local``: Gemma 3 270M behind llama-cpp-python's server,
asked through the ``openai`` client): what it answers where its extra is installed, and one
line naming the extra where it is not."""

import pytest

from avmc.cli import main
from avmc.llm.local import local_available

LIMITS = {"stiffness_n_per_m": (20.0, 1500.0), "damping_n_s_per_m": (2.0, 120.0)}


@pytest.mark.skipif(local_available(), reason="the local extra is installed")
def test_without_its_extra_the_local_backend_is_one_line_naming_it(capsys):
    assert main(["advise", "--llm", "local", "--task", "Reach it."]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'avmc[local]'" in err[0], err


def test_the_local_backend_takes_no_model_url_or_priority(capsys):
    if not local_available():
        pytest.skip("the local extra is not installed")
    assert main(["advise", "--llm", "local", "--llm-model", "x", "--task", "Reach it."]) == 2
    assert "takes no" in capsys.readouterr().err


@pytest.mark.slow(weight=30)
def test_the_local_model_reads_a_task_through_the_openai_path(tmp_path, capsys):
    if not local_available():
        pytest.skip("the local extra is not installed")
    from avmc.llm.advisors import LocalAdvisor
    from avmc.llm.guidance import extract_json

    advisor = LocalAdvisor(LIMITS, cache_dir=tmp_path / "llm", log=lambda _: None)
    try:
        call = advisor.advise("Reach the target as fast as you can; nothing there can break.",
                              None, 1)
    finally:
        advisor.server.stop()
    # the server answered every attempt; a 270M model may still write no classification
    assert call.backend == "local" and call.attempts >= 1 and call.messages
    assert not any("Connection" in e or "deadline" in e for e in call.errors), call.errors
    if not call.fallback:
        assert extract_json(call.raw_answer)["priority"] in (
            "safety", "compliance", "efficiency", "balanced")
        assert call.parsed().priority_source == "llm"
