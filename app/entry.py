"""The `linea` console entry point: subcommands go to the CLI, anything else opens the GUI."""

from __future__ import annotations

import sys

CLI_COMMANDS = ("reconstruct", "benchmark", "-h", "--help")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in CLI_COMMANDS:
        from core.cli import main as cli_main

        return cli_main(argv)
    from .launcher import launch  # Qt is imported only for the GUI

    return launch(argv)


if __name__ == "__main__":
    sys.exit(main())
