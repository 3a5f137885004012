"""The commands' entry point: ``python -m experiments.<name>`` runs ``cli.run(main)``.

It is ``absl.app.run(main)`` with one difference: a ``app.UsageError`` raised by ``main`` (bad
input found before any work: a missing folder, an unknown name, a refused combination of
flags) is reported as one line on stderr, ``experiments.<name>: <message>``, then a pointer
to ``--help``, with exit status 1. absl prints the command's whole usage text (its flags'
help, about 200 lines for the train command) before the message instead. Flag-parsing errors
(a value out of range or of the wrong type) are absl's own one line already.
``ssl_pose.reproduction.in_process.run_command`` reports a usage error the same way.
"""
from __future__ import annotations

import os
import sys
from typing import Callable

from absl import app

HELP_POINTER = "Pass --help to see the flags."


def command_name(main: Callable) -> str:
    """The module name of ``main``'s command (``experiments.train``), as ``python -m`` ran it;
    the script's file name when it was run as a file."""
    spec = getattr(sys.modules.get(main.__module__), "__spec__", None)
    return spec.name if spec is not None else os.path.basename(sys.argv[0])


def run(main: Callable[[list[str]], int | None],
        setup: Callable[[], None] | None = None) -> None:
    """``app.run(main)`` with a usage error reported as one line (module docstring).

    ``setup``, when given, runs once the flags are parsed, before ``main``, outside it (so not
    when ``ssl_pose.reproduction.in_process`` runs ``main``): what a command does to its own
    process, such as an environment variable for TensorFlow. A ValueError it raises is
    reported as a usage error."""
    name = command_name(main)

    def main_with_one_line_usage_errors(argv):
        try:
            if setup is not None:
                try:
                    setup()
                except ValueError as error:
                    raise app.UsageError(str(error)) from None
            return main(argv)
        except app.UsageError as error:
            sys.exit(f"{name}: {error}\n{HELP_POINTER}")

    app.run(main_with_one_line_usage_errors)
