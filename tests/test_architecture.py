"""The layers point one way, and nothing in the repository points outside it."""

import ast
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "avmc"
# bottom to top (docs/design.md): a module may import its own layer and the ones below
LAYERS = ("errors", "assets", "robot", "control", "envs", "evaluation", "llm", "rl",
          "experiments", "cli")
BOTTOM = ("_headless",)  # no avmc imports: below every layer


def _layer(module: str) -> int:
    parts = module.split(".")
    if parts == ["avmc"] or parts[1] == "__main__":
        return len(LAYERS)  # the package's public API and `python -m avmc` sit on top
    if parts[1] in BOTTOM:
        return -1
    return LAYERS.index(parts[1])


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every avmc module a file imports, at module level or inside a function."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("avmc"):
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.startswith("avmc")]
    return found


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


SOURCES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_down_the_layers(path):
    module = _module(path)
    if module == "avmc":
        return
    own = _layer(module)
    upward = [f"line {line}: {target}" for line, target in _imports(path)
              if target != "avmc" and _layer(target) > own]
    assert not upward, f"{module} ({LAYERS[own]}) imports from higher layers: {upward}"


def test_the_cli_is_imported_by_nothing():
    users = [p for p in SOURCES if "cli" not in p.relative_to(PACKAGE).parts
             and p != PACKAGE / "__main__.py"  # `python -m avmc`: the command itself
             and any(t.startswith("avmc.cli") for _, t in _imports(p))]
    assert not users


# what a clone does not have: the starting design and the paper's folder beside the repository
# (spelt in pieces, so that this file does not name them itself)
OUTSIDE_NAMES = ("DESIGN" + ".md", ".." + "/shared", "shared" + "/seeds")


def test_no_file_points_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    offenders = []
    for name in tracked:
        path = ROOT / name
        if path.suffix not in (".py", ".md", ".toml", ".txt", ".yaml", ".yml", "") \
                or not path.is_file():
            continue
        text = path.read_text(errors="ignore")
        for word in OUTSIDE_NAMES:
            if word in text:
                offenders.append(f"{name}: {word}")
    assert not offenders


def _module_of(target: str) -> str | None:
    """The avmc module an import names (``from avmc.x import y``: avmc.x.y if that is a module,
    else avmc.x); None outside the package."""
    if not target.startswith("avmc.") and target != "avmc":
        return None
    path = PACKAGE.parent.joinpath(*target.split("."))
    return target if path.with_suffix(".py").exists() or path.is_dir() else None


def _import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in SOURCES:
        module = _module(path)
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("avmc"):
                names = [f"{node.module}.{a.name}" for a in node.names]
                found = [m for m in map(_module_of, names) if m is not None]
                targets.update(found or [node.module])
            elif isinstance(node, ast.Import):
                targets.update(a.name for a in node.names if a.name.startswith("avmc"))
        graph[module] = {t for t in targets if t != module and t != "avmc"}
    return graph


def test_no_import_circle():
    """Not even through an import inside a function: report <-> study was one."""
    graph, state, cycles = _import_graph(), {}, []

    def visit(module: str, stack: list[str]) -> None:
        state[module] = "open"
        for target in sorted(graph.get(module, ())):
            if state.get(target) == "open":
                cycles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target, [*stack, target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state and module != "avmc":
            visit(module, [module])
    assert not cycles


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_every_function_is_short(path):
    long = [f"{node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
            and node.end_lineno - node.lineno + 1 > 80]
    assert not long


def test_the_cli_is_thin():
    sizes = {p.name: len(p.read_text().splitlines()) for p in (PACKAGE / "cli").glob("*.py")}
    assert max(sizes.values()) <= 400, sizes


# parameters that take env settings as a mapping on purpose: the public evaluator (settings
# read from a file) and the JSON a Lyapunov PPO model saves in its zip
MAPPING_ENV_PARAMETERS = {("evaluation/evaluate.py", "evaluate", "env"),
                          ("rl/lyapunov.py", "__init__", "env_config")}


def test_env_settings_travel_as_an_env_config():
    found = []
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.FunctionDef):
                continue
            for arg in node.args.args + node.args.kwonlyargs:
                text = ast.unparse(arg.annotation) if arg.annotation is not None else ""
                key = (str(path.relative_to(PACKAGE)), node.name, arg.arg)
                if arg.arg in ("env", "env_config", "env_settings") \
                        and ("dict" in text or "Mapping" in text) \
                        and key not in MAPPING_ENV_PARAMETERS:
                    found.append(key)
    assert not found


def test_the_papers_numbers_are_typed_once():
    """Every number of the paper the report cites is written in experiments/claims.py only."""
    import re

    from avmc.experiments.claims import PAPER_CLAIMS

    values = [re.sub(r"(Sec|Figs?)\.\s*[\d.-]+", "", c.paper) for c in PAPER_CLAIMS.values()]
    numbers = {n for value in values for n in re.findall(r"\d+\.\d+", value)}
    assert {"0.0762", "0.0858", "0.150", "0.429", "0.108", "0.200", "22.6"} <= numbers
    home = PACKAGE / "experiments" / "claims.py"
    spelled = [f"{p.relative_to(PACKAGE)}: {n}" for p in SOURCES if p != home
               for n in numbers if re.search(rf"(?<![\d.]){re.escape(n)}(?![\d])", p.read_text())]
    assert not spelled


def test_the_default_configuration_is_stated_once():
    import re

    pattern = re.compile(r"""(default|DEFAULT)[^\n]*["']4-6-E["']|["']4-6-E["']\s*\)?\s*#""")
    found = [str(p.relative_to(PACKAGE)) for p in SOURCES if pattern.search(p.read_text())]
    assert found == ["control/configuration.py"]


def test_a_trained_runs_layout_is_spelled_in_rl_run_only():
    import re

    pattern = re.compile(r"""["'](seed-\*|stage-\*|model\.zip)["']|f["'](seed|stage)-\{""")
    found = [f"{p.relative_to(PACKAGE)}: {m.group(0)}" for p in SOURCES
             if p != PACKAGE / "rl" / "run.py" for m in pattern.finditer(p.read_text())]
    # the advisor's record of a stage (llm/stage-N.json) is not a run folder
    assert found == ['experiments/refine.py: f"stage-{']


def test_the_docs_say_what_the_code_does_now():
    """History goes to CHANGELOG.md: docs/advisor.md stays a reference of the shipped reader
    (at most 350 lines, its score on the split no model was trained on), not the story of
    the rounds before it."""
    doc = (ROOT / "docs" / "advisor.md").read_text()
    assert len(doc.splitlines()) <= 350
    assert "**`test17`**" in doc and "### History" not in doc
    assert "Before this changelog" in (ROOT / "CHANGELOG.md").read_text()


def test_the_package_ships_what_it_reads_and_no_evaluation_split():
    from importlib import resources

    from avmc.llm.corpus import HANDWRITTEN, OUTSIDE, TEST

    shipped = resources.files("avmc.llm.corpus")
    for name in [n for pair in (*HANDWRITTEN, TEST) for n in pair] + ["clauses"]:
        assert shipped.joinpath(f"{name}.jsonl").is_file(), name  # avmc train-reader reads it
    for name in (*OUTSIDE, "test15", "test15_pairs", "test16", "test16_pairs"):
        assert not shipped.joinpath(f"{name}.jsonl").is_file(), name
        assert (ROOT / "tests" / "data" / "reader" / f"{name}.jsonl").is_file(), name
