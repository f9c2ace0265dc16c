"""Run the avmc CLI as if only the base package were installed: every module of the optional
extras fails to import (tests/test_ecosystem.py)."""

import importlib.util
import sys

from avmc.errors import EXTRAS

BLOCKED = {m for modules in EXTRAS.values() for m in modules} | {"sb3_contrib"}


class _Absent:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, _Absent())
_find_spec = importlib.util.find_spec
importlib.util.find_spec = lambda name, *a, **k: (None if name.split(".")[0] in BLOCKED
                                                  else _find_spec(name, *a, **k))

from avmc.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))
