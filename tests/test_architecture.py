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


def _layer(module: str) -> int:
    parts = module.split(".")
    if parts == ["avmc"]:
        return len(LAYERS)  # the package's public API sits on top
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
