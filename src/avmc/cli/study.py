"""Commands of the study: reproduce (the paper's study with REPORT.md) and docs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from avmc.cli.options import (
    UsageError,
    env_choice,
    env_options,
    episodes,
    items,
    jobs,
    llm_options,
    positive_int,
    run_options,
    seed,
)
from avmc.envs.readings import DEFAULT_READING
from avmc.evaluation.records import read_json

__all__ = ["add_commands"]


def cmd_reproduce(args: argparse.Namespace) -> int:
    from avmc.experiments.reproduce import reproduce
    from avmc.experiments.study import SCALES, Study, StudySettings

    choice = env_choice(args, reading=False, configuration=False)
    settings = StudySettings(args.llm, args.task, args.llm_model, args.llm_base_url,
                             args.reading or DEFAULT_READING, choice.overrides())
    if args.executor == "local" and args.ray_address:
        raise UsageError("--ray-address is for --executor ray (leave out --executor local)")
    executor = args.executor or ("ray" if args.ray_address else "local")
    report = reproduce(Path(args.out), Study(SCALES[args.scale], settings), executor,
                       args.jobs, args.ray_address, only_family=args.only_family)
    jobs = read_json(report.with_name("study.json"), "study record")["jobs"]
    if jobs.get("lost"):
        print(f"avmc: error: {jobs['lost']}: {len(jobs['done']) + len(jobs['skipped'])} jobs "
              f"finished and are kept, {len(jobs['failed'])} were lost while running and "
              f"{len(jobs['blocked'])} never started; {report} holds what finished; rerun the "
              f"same command against a live cluster (its --ray-address) to resume",
              file=sys.stderr)
        return 1
    if jobs["failed"] or jobs["blocked"]:
        print(f"avmc: error: {len(jobs['failed'])} jobs failed and {len(jobs['blocked'])} "
              f"were blocked: {report} is incomplete (its Jobs section says why)",
              file=sys.stderr)
        return 1
    return 0


def cmd_docs_baselines(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import prepare_output_file
    from avmc.experiments.docs import write_baselines_doc

    out = prepare_output_file(Path(args.out), (".md",), "--out")
    print(f"baselines -> {write_baselines_doc(out, args.episodes, args.seed)}")
    return 0


def cmd_docs_study(args: argparse.Namespace) -> int:
    from avmc.experiments.docs import update_study_doc

    studies = {}
    for item in items(args.study):
        scale, _, folder = item.partition("=")
        if not folder:
            raise UsageError(f"--study: expected SCALE=FOLDER, got {item!r}")
        studies[scale] = Path(folder)
    for target in args.out:
        print(f"study sections -> {update_study_doc(Path(target), studies)}")
    return 0


def cmd_report_conditioned(args: argparse.Namespace) -> int:
    from avmc.evaluation.records import folder_lock, prepare_output_dir, write_json
    from avmc.experiments.conditioned_report import conditioned_markdown, conditioned_record
    from avmc.experiments.plots import plot_simplex_gains

    out = prepare_output_dir(Path(args.out), "report folder")
    with folder_lock(out, "report folder"):
        record = conditioned_record(Path(args.controller), args.episodes, args.seed,
                                    args.optimum_trials, args.optimum_episodes,
                                    args.simplex_resolution,
                                    log=lambda line: print(line, flush=True))
        write_json(out / "conditioned.json", record)
        figure = plot_simplex_gains(record["simplex"], out / "simplex_gains.png")
        seed = Path(record["simplex"]["run"]).name
        text = conditioned_markdown(record) + (
            f"\n![mean gains of {seed} over the priority simplex]({figure.name})\n")
        (out / "REPORT.md").write_text(text, encoding="utf-8")
    print(f"one policy for every text: {len(record['texts'])} texts, "
          f"{record['wall_time_s']:.0f} s -> {out / 'REPORT.md'}")
    return 0


def add_commands(sub, parser_class) -> None:
    """reproduce, report-conditioned, docs baselines / study."""
    from avmc.experiments.spec import FAMILIES, SCALES

    p = sub.add_parser("reproduce", help="the paper's study end to end, with REPORT.md")
    llm_options(p)
    env_options(p)
    p.add_argument("--scale", choices=tuple(SCALES), default="quick",
                   help="smoke (minutes, a check), quick (about 20 min on 2 cores) or full "
                        "(the paper's 5 seeds x 300 000 steps)")
    p.add_argument("--executor", choices=("local", "ray"), default=None,
                   help="local process pool (the default), or Ray (the default with "
                        "--ray-address)")
    p.add_argument("--jobs", type=jobs, default=2, help="jobs in parallel")
    p.add_argument("--only-family", choices=tuple(FAMILIES), default=None,
                   help="run only the jobs of one task family's sections (its gain laws, "
                        "trainings, evaluations and, for dynamic, its stability): REPORT.md "
                        "then holds those sections alone")
    p.add_argument("--ray-address", default=None,
                   help="an existing Ray cluster, HOST:PORT or auto (implies --executor ray)")
    run_options(p, "study folder", with_seed=False)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("report-conditioned",
                       help="a conditioned policy on the study's texts and the report's, beside "
                            "each text's constant optima (REPORT.md, a figure)")
    p.add_argument("--controller", required=True,
                   help="the folder of an avmc train --conditioned run (its seed-N runs)")
    p.add_argument("--episodes", type=episodes, default=30, help="held-out episodes a text")
    p.add_argument("--optimum-trials", type=int, default=60,
                   help="CMA-ES trials of each text's shaped optimum (0: leave it out)")
    p.add_argument("--optimum-episodes", type=episodes, default=32,
                   help="training scenarios per trial")
    p.add_argument("--simplex-resolution", type=positive_int, default=10,
                   help="steps a side of the priority grid the figure is drawn on")
    run_options(p, "report folder (REPORT.md, conditioned.json, simplex_gains.png)")
    p.set_defaults(func=cmd_report_conditioned)

    p = sub.add_parser("docs", help="regenerate the numbers in the docs from runs")
    docs = p.add_subparsers(dest="page", required=True, parser_class=parser_class)
    q = docs.add_parser("baselines", help="docs/baselines.md, evaluated now")
    q.add_argument("--episodes", type=episodes, default=50, help="held-out episodes")
    q.add_argument("--seed", type=seed, default=0, help="seed of those episodes (default 0)")
    q.add_argument("--out", default="docs/baselines.md", help="the page to write")
    q.set_defaults(func=cmd_docs_baselines)
    q = docs.add_parser("study", help="the marked study sections of docs/study.md")
    q.add_argument("--study", nargs="+", required=True, help="SCALE=FOLDER of finished studies")
    q.add_argument("--out", nargs="+", default=["docs/study.md"], help="the pages to update")
    q.set_defaults(func=cmd_docs_study)
