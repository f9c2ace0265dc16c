"""Commands of the advisor: advise (the Guidance for a task) and train-reader (its reader)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from avmc.cli.options import (
    MAX_TASK_CHARS,
    episodes,
    inference_threads,
    llm_options,
    make_advisor,
    nodes_option,
    positive_int,
    seed,
)
from avmc.errors import InputError, require_extras
from avmc.evaluation.records import escape_controls, redact, to_json

__all__ = ["add_commands"]


def cmd_advise(args: argparse.Namespace) -> int:
    from avmc.envs.config import EnvConfig

    feedback = None
    if args.feedback is not None:
        from avmc.experiments.refine import feedback_of_run

        inference_threads()
        feedback, env = feedback_of_run(Path(args.feedback), args.episodes, args.seed)
    else:
        env = EnvConfig() if args.nodes is None else EnvConfig(configuration=args.nodes)
    advisor = make_advisor(args, env)
    stage = 1 if feedback is None else feedback.stage + 1
    if args.tasks_file is not None:
        return _advise_batch(args, advisor, feedback, stage)
    call = advisor.advise(args.task, feedback, stage)
    if args.json:
        record = call.parsed().model_dump(mode="json")
        if args.explain:
            record = {"guidance": record, "explanation": call.explanation, "notes": call.notes,
                      "backend": call.backend, "fallback": call.fallback,
                      "errors": call.errors}
        print(to_json(record))  # strict JSON, secrets redacted
    else:
        guidance = call.parsed()
        print(f"labels: {', '.join(guidance.present()) or 'none'}")
        for label in guidance.present():
            print(f"  {label}: lambda {guidance.weights[label]:.4f}")
        print(f"thresholds: {guidance.thresholds.model_dump()}")
        # a model's text reaches the terminal with its control characters escaped
        print(escape_controls(redact(f"rationale: {guidance.rationale}"), keep=""))
        if args.explain:
            print(escape_controls(redact("\n".join(explanation_lines(call.explanation)))))
    return 0


def explanation_lines(explanation: dict | None) -> list[str]:
    """``--explain`` for a reader: each clause's reading and weight, the weighted evidence
    that ranked the priorities, the thresholds the text states, the rule of each label."""
    if not explanation:
        return ["explanation: none (the answer came from the cache or a model)"]
    lines = [f"priorities from: {explanation.get('priority_source')}"]
    reading = explanation.get("reading") or {}
    if reading.get("clauses"):
        lines.append("clauses (weight, read as, p, why):")
        for c in reading["clauses"]:
            why = "; ".join(c.get("markers", [])) or "plain"
            lines.append(f"  {c['weight']:>5.2f}  {c['read_as']:<12} {c['p']:.2f}  "
                         f"{c['clause']!r}  [{why}]")
        evidence = ", ".join(f"{k} {v:+.2f}" for k, v in reading.get("evidence", {}).items())
        whole = reading.get("whole_text_probabilities")
        if not whole:
            lines.append(f"ranking (weighted asked minus dismissed): {evidence} -> "
                         f"{reading.get('note', '')}")
        else:
            def shown(p: dict) -> str:
                return ", ".join(f"{k} {v:.2f}" for k, v in p.items())

            lines.append(f"ranking (weighted asked minus dismissed): {evidence}")
            lines.append(f"  read by the clauses: {shown(reading['discourse_probabilities'])}")
            lines.append(f"  read as a whole:     {shown(whole)}")
            lines.append(f"  their product:       {shown(reading['probabilities'])} -> "
                         f"{reading.get('note', '')}")
    stated = explanation.get("stated_thresholds") or []
    lines.append("stated thresholds: " + (", ".join(
        f"{t['name']} = {t['value']:g} ({t['phrase']!r})" for t in stated) or "none"))
    for label, rule in (explanation.get("rules") or {}).items():
        lines.append(f"{label}: {rule}")
    return lines


def _advise_batch(args: argparse.Namespace, advisor, feedback, stage: int) -> int:
    """One JSON Guidance per line of --tasks-file, in order (the encoder loads once)."""
    path = Path(args.tasks_file)
    try:
        tasks = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"--tasks-file {path} cannot be read: {err}") from None
    if not tasks:
        raise InputError(f"--tasks-file {path} holds no task (one per line)")
    for number, text in enumerate(tasks, 1):  # the cap --task has, per line
        if len(text) > MAX_TASK_CHARS:
            raise InputError(f"--tasks-file {path}: task {number} has {len(text)} characters, "
                             f"more than {MAX_TASK_CHARS}")
    many = getattr(advisor, "advise_many", None)
    calls = many(tasks, feedback, stage) if many else [advisor.advise(t, feedback, stage)
                                                       for t in tasks]
    for task, call in zip(tasks, calls, strict=True):
        record = {"task": task, **call.parsed().model_dump(mode="json")}
        if args.explain:
            record["explanation"] = call.explanation
        print(to_json(record, indent=None))
    return 0


def cmd_train_reader(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file, write_json
    from avmc.llm.corpus import HANDWRITTEN
    from avmc.llm.reader import save_weights, scored_reader

    require_extras("llm", "rl")  # the encoder's tokenizer, and torch to train its adapters

    if args.cross_validate:
        from avmc.llm.reader import cross_validate_reader

        print("weight  text_l2  " + "  ".join(f"{t:>14}" for t, _ in HANDWRITTEN)
              + "            mean  (texts / pairs)")
        for row in cross_validate_reader(seed=args.seed, texts=args.texts):
            cells = "  ".join(f"{a:>8.3f} / {p:.2f}" for a, p in row["held_out"].values())
            print(f"{row['handwritten_weight']:>6}  {row['text_l2']:>7g}  {cells}  "
                  f"{row['mean'][0]:>8.3f} / {row['mean'][1]:.2f}")
        return 0
    out = prepare_output_file(Path(args.out), (".npz",), "--out")
    from avmc.llm.adapter import EPOCHS
    from avmc.llm.reader import WHOLE_TEXT_EPOCHS

    print(f"training the task reader: the clause adapter ({EPOCHS} epochs), the text stage, "
          f"the whole-text model ({WHOLE_TEXT_EPOCHS} epochs); about 6 min on 2 cores",
          file=sys.stderr, flush=True)
    weights, record = scored_reader(args.seed, args.texts, args.handwritten_weight,
                                    log=lambda line: print(line, file=sys.stderr, flush=True))
    save_weights(weights, out)
    report = write_json(out.with_suffix(".json"), record)
    for split in [f"train_{texts}" for texts, _ in HANDWRITTEN] + ["test"]:
        s = record[split]
        print(f"{split}: largest lambda on the label for {s['largest_lambda_on_label']:.3f} of "
              f"{s['n']} texts; safety ratio higher in {s['pairs_safety_ratio_higher']:.2f} of "
              f"{s['pairs_n']} pairs")
    print(f"-> {out}, {report}")
    return 0


def add_commands(sub) -> None:
    """advise, train-reader."""
    p = sub.add_parser("advise", help="print the Guidance the advisor would return")
    llm_options(p)
    nodes_option(p)
    p.add_argument("--feedback", default=None, help="a finished run (or stage) folder to judge")
    p.add_argument("--episodes", type=episodes, default=10,
                   help="held-out episodes evaluated for --feedback")
    p.add_argument("--seed", type=seed, default=0, help="seed of those episodes (default 0)")
    p.add_argument("--json", action="store_true", help="print the Guidance as JSON")
    p.add_argument("--tasks-file", default=None,
                   help="a file of tasks, one per line: print one JSON Guidance per line")
    p.add_argument("--explain", action="store_true",
                   help="also the cue priorities and the rule behind each label")
    p.set_defaults(func=cmd_advise)

    p = sub.add_parser("train-reader", help="train the offline advisor's task reader on the "
                                            "corpus (llm/corpus) and score it")
    p.add_argument("--seed", type=seed, default=0, help="training seed (default 0)")
    p.add_argument("--texts", type=positive_int, default=3000, help="generated training texts")
    p.add_argument("--handwritten-weight", type=int, default=30,
                   help="repetitions of each hand-written training text (0: generated only)")
    p.add_argument("--cross-validate", action="store_true",
                   help="print the leave-one-set-out scores that chose the weight; train nothing")
    p.add_argument("--out", default="reader.npz",
                   help="weights file (.npz, default reader.npz here; the shipped reader is "
                        "src/avmc/llm/reader.npz of the repository)")
    p.set_defaults(func=cmd_train_reader)
