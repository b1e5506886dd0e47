"""The README's two Quick-start commands are the ones CI and users run: keep them in step."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def quick_start_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", section, re.S)]


def test_quick_start_has_exactly_two_commands():
    commands = quick_start_commands()
    assert len(commands) == 2
    assert all("\n" not in c for c in commands)
    assert commands[0].startswith("packaging/setup.sh") and "--run" in commands[0]
    assert commands[1].startswith("packaging/setup.sh --test") and "pytest" in commands[1]


def test_ci_runs_the_readme_test_command_verbatim():
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert quick_start_commands()[1] in ci_lines


def test_the_sample_the_main_command_opens_exists():
    sample = ROOT / quick_start_commands()[0].split()[-2]
    assert any(p.suffix == ".png" for p in sample.iterdir())
    assert (sample / "calib.txt").is_file() and (sample / "LICENSE.md").is_file()


def test_the_exit_code_table_is_core_errors_table():
    from core import errors

    text = (ROOT / "README.md").read_text()
    table = text.split("| exit code | meaning |", 1)[1].split("\n\n", 1)[0]
    documented = sorted(int(m) for m in re.findall(r"^\| (\d+) \|", table, re.M))
    defined = sorted(getattr(errors, name) for name in dir(errors) if name.startswith("EXIT_"))
    assert documented == defined
