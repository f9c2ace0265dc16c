"""Every `avmc` command of the README runs as written, at small budgets (issue: Clients III)."""

import re
import shlex
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# run elsewhere, or too long for the suite, each with the test that covers it instead
SKIPPED = {
    "train-reader": "about 6 min (test_ecosystem checks it starts and names its extra)",
    "reproduce": "the smoke study (tests/test_study.py runs `avmc reproduce --scale smoke`, "
                 "and a real Ray head runs it in tests/test_ecosystem.py)",
    "sac.zip": "made by the README's Python example (tests/test_ecosystem.py's SAC test)",
    "logs/ppo/avmc-PandaReach-v1_1": "made by rl-zoo3 (tests/test_clients_four.py evaluates "
                                     "a folder laid out as the zoo writes it)",
}
# small budgets: an option's value, or options added to a command (at the end, as a user would)
BUDGETS = {"--steps": "6144", "--trials": "2", "--episodes": "1", "--states": "20",
           "--seeds": "0", "--jobs": "1"}  # 6144 steps: 768 an env, an episode ends (600)
ADDED = {"refine": ["--start-trials", "2", "--start-episodes", "1", "--eval-episodes", "1"],
         "shaped-optimum": ["--trials", "2", "--episodes-per-trial", "1", "--episodes", "1"],
         "schedule": ["--trials", "2", "--episodes-per-trial", "1", "--episodes", "1"],
         "certify": ["--episodes", "1"], "sweep": ["--episodes", "1"],
         "eval": ["--episodes", "1"], "robustness": ["--episodes", "1"],
         "tune-baseline": ["--episodes-per-trial", "1"],
         "train --conditioned": ["--pool-trials", "2", "--pool-episodes", "1"],
         "report-conditioned": ["--episodes", "2", "--optimum-trials", "1",
                                "--optimum-episodes", "1", "--simplex-resolution", "2"]}


def readme_commands() -> list[str]:
    """The `avmc` lines of the README's bash blocks, continuation lines joined, comments cut."""
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    text = "\n".join(blocks).replace("\\\n", " ")
    lines = [line.split("  #")[0].split(" # ")[0].strip() for line in text.splitlines()]
    return [line for line in lines if line.startswith("avmc ")]


def as_run(command: str, out: Path, k: int) -> list[str]:
    """The command with each choice at its first option, optional parts left out, placeholders
    filled and small budgets."""
    command = re.sub(r"\s*\[[^\]]*\]", "", command)
    argv = [word.split("|")[0] if "|" in word and not word.startswith('"') else word
            for word in shlex.split(command)][1:]
    argv = [{"DIR": str(out / f"out-{k}"), "tasks.txt": str(out / "tasks.txt")}.get(w, w)
            for w in argv]
    for i, word in enumerate(argv[:-1]):
        if word in BUDGETS:
            argv[i + 1] = BUDGETS[word]
    added = ADDED.get("train --conditioned" if argv[:1] == ["train"] and "--conditioned" in argv
                      else argv[0], [])
    pairs = [added[j:j + 2] for j in range(0, len(added), 2)]
    return argv + [w for option, value in pairs if option not in argv for w in (option, value)]


@pytest.mark.slow(weight=60)
def test_every_avmc_command_of_the_readme_runs_as_written(tmp_path, monkeypatch, capsys):
    """In this process (`avmc.cli.main`, what the `avmc` script calls), in a fresh folder."""
    from avmc.cli import main

    commands = readme_commands()
    assert len(commands) >= 20
    (tmp_path / "tasks.txt").write_text("never press on the obstacle\nreach fast\n")
    monkeypatch.chdir(tmp_path)
    ran = []
    for k, command in enumerate(commands):
        if any(word in command.split() for word in SKIPPED):
            continue
        argv = as_run(command, tmp_path, k)
        start = time.monotonic()
        status = main(argv)
        assert status == 0, (command, argv, capsys.readouterr().err[-2000:])
        ran.append((argv[0], round(time.monotonic() - start)))
    print(ran)  # (command, seconds): pytest -s shows them
    assert {"train", "eval", "refine", "plot", "advise", "sweep", "certify"} <= {r for r, _ in ran}
