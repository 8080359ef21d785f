"""Docs that cannot drift: generated pages are current, every command has help and examples."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from tdoa_cli.cli import docgen
from tdoa_cli.cli.main import main


@pytest.mark.parametrize("fname", sorted(docgen.GENERATED))
def test_generated_docs_are_current(fname: str) -> None:
    text = docgen.GENERATED[fname]()
    on_disk = (docgen.DOCS / fname).read_text(encoding="utf-8")
    assert on_disk == text, f"docs/{fname} is stale: run python -m tdoa_cli.cli.docgen"


def _commands() -> dict[str, click.Command]:
    ctx = click.Context(main, info_name="tdoa")
    out = {}
    for name in main.list_commands(ctx):
        cmd = main.get_command(ctx, name)
        assert cmd is not None, name
        out[name] = cmd
    return out


def test_every_command_has_help_examples_and_option_help() -> None:
    commands = _commands()
    assert commands
    for name, cmd in commands.items():
        r = CliRunner().invoke(main, [name, "--help"])
        assert r.exit_code == 0, name
        assert cmd.help and "Examples:" in cmd.help, f"tdoa {name} has no examples in its help"
        for p in cmd.params:
            if isinstance(p, click.Option):
                assert p.help, f"tdoa {name} {p.opts[0]} has no help text"
        assert name in (docgen.DOCS / "cli.md").read_text(encoding="utf-8")


def test_the_static_command_table_matches_the_command_modules() -> None:
    """``tdoa --help`` shows the table without importing the modules: it must say what they say."""
    import pkgutil

    from tdoa_cli.cli import commands as pkg
    from tdoa_cli.cli.commands import COMMANDS

    modules = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    assert {mod for mod, _ in COMMANDS.values()} == modules
    for name, cmd in _commands().items():
        assert cmd.name == name
        assert cmd.short_help == COMMANDS[name][1], name
        assert COMMANDS[name][1] in CliRunner().invoke(main, ["--help"], terminal_width=200).output


def test_help_imports_neither_numpy_nor_the_library() -> None:
    """Every help screen, shown in one fresh interpreter one after the other, imports nothing heavy.

    ``sys.modules`` only grows, so the heavy modules present after each screen include everything
    that screen imported: a screen that loads NumPy shows at its own line, as it would alone.
    """
    import json
    import subprocess
    import sys

    screens = [["--help"], *([c, "--help"] for c in sorted(_commands()))]
    code = (
        "import json, sys\n"
        "from tdoa_cli.cli.main import main\n"
        f"for args in {screens!r}:\n"
        "    try:\n"
        "        main(args)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "    heavy = sorted(m for m in ('numpy', 'scipy', 'mcap', 'tdoa_cli.estimation',"
        " 'tdoa_cli.analysis', 'tdoa_cli.io.logio') if m in sys.modules)\n"
        "    print(json.dumps([args, heavy]), file=sys.stderr)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    seen = [json.loads(line) for line in r.stderr.splitlines() if line.startswith('[["')]
    assert [args for args, _ in seen] == screens, r.stderr
    assert all(heavy == [] for _, heavy in seen), seen
