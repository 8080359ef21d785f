"""The core library imports without click or rich, and never imports the CLI.

The modules are discovered, not listed by hand: every module of the package outside
``tdoa_cli.cli`` is core. The layer order itself is the import-linter contract in
``pyproject.toml`` (``lint-imports``, run by CI).
"""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from typing import Any

import pytest

import tdoa_cli


def _core_modules() -> list[str]:
    names = [
        m.name
        for m in pkgutil.walk_packages(tdoa_cli.__path__, prefix="tdoa_cli.")
        if not (m.name == "tdoa_cli.cli" or m.name.startswith("tdoa_cli.cli."))
        and m.name != "tdoa_cli.__main__"
    ]
    assert len(names) > 20, names  # the walk found the package
    return sorted(names)


# One fresh interpreter serves both tests (each child costs a Python start-up and the imports of
# the whole library): click and rich are blocked, every core module is imported, and a finder at
# the head of ``sys.meta_path`` records every *attempt* to import ``tdoa_cli.cli`` or a module
# under it. An attempt is recorded even when it fails (as it would with click blocked) or is
# caught by the importer, so the second check sees at least what it saw in a child of its own.
_CHILD = """
import json, sys

class _Watch:
    seen = []

    def find_spec(self, name, path=None, target=None):
        if name == "tdoa_cli.cli" or name.startswith("tdoa_cli.cli."):
            self.seen.append(name)
        return None  # the normal finders import it (or fail to)

sys.meta_path.insert(0, _Watch())
sys.modules["click"] = None
sys.modules["rich"] = None
ok = True
for name in json.loads(sys.argv[1]):
    try:
        __import__(name)
    except Exception as err:
        ok = False
        print(f"{name}: {type(err).__name__}: {err}", file=sys.stderr)
loaded = [m for m in sys.modules if m == "tdoa_cli.cli" or m.startswith("tdoa_cli.cli.")]
print(json.dumps({"ok": ok, "cli": sorted({*_Watch.seen, *loaded})}))
"""


@pytest.fixture(scope="module")
def child() -> tuple[int, dict[str, Any], str]:
    """``(exit status, the child's report, its stderr)`` of the one import check."""
    r = subprocess.run(
        [sys.executable, "-c", _CHILD, json.dumps(_core_modules())],
        capture_output=True,
        text=True,
        check=False,
    )
    report = json.loads(r.stdout) if r.returncode == 0 and r.stdout.strip() else {}
    return r.returncode, report, r.stdout + r.stderr


def test_core_modules_import_without_click_or_rich(child: tuple[int, dict[str, Any], str]) -> None:
    code, report, text = child
    assert code == 0 and report.get("ok") is True, text


def test_nothing_in_the_core_imports_the_cli(child: tuple[int, dict[str, Any], str]) -> None:
    code, report, text = child
    assert code == 0 and report.get("cli") == [], text
