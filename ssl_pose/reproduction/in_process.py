"""Running a command (``python -m experiments.<name> ARGS``) in this interpreter instead of a
child one, for callers that run many commands and would otherwise import TensorFlow once per
command (the tests of the paper tables; ``runs.Runner(in_process=True)``).

The commands define their flags in absl's global ``FLAGS`` (``define_flags()``), and the
train, evaluate and pseudo-label commands share flag names (``--dataset``, ``--data_root``,
...). For one call, :func:`run_command` therefore learns the names the command defines (its
``define_flags()`` run once on an empty ``FLAGS``), sets aside the flags already in ``FLAGS``
under those names (another command's, or an earlier call's), lets the command define its own
(at their defaults), parses ``ARGS`` into them, runs its ``main``, then removes them and puts
the set-aside flags back, values included. ``FLAGS`` is left parsed or unparsed as it was
(unparsing resets every flag to its default, as ``FLAGS.unparse_flags`` does), and absl's
logging verbosity, which the commands lower, is restored.

The exit status is the one ``python -m`` would give: what ``main`` returns (None: 0), a
``SystemExit``'s code, and 1 after a flag-parsing or usage error (the message on stderr,
without the usage text ``absl.app.run`` prints before it) or any other exception (its
traceback on stderr, as an uncaught exception prints it). The command's output goes to this
process's stdout / stderr. Differences from a child process: the current folder is not changed
to the repository root (the table runner passes absolute paths), the environment is this
process's, and what a command changes of the process beyond the flags stays changed (the train
command leaves Python's, NumPy's and TensorFlow's global random generators seeded).
"""
from __future__ import annotations

import contextlib
import importlib
import sys
import traceback
from typing import Sequence

from absl import app, flags, logging

FLAGS = flags.FLAGS


def run_command(module: str, args: Sequence[str]) -> int:
    """Runs ``python -m <module> <args>`` in this process; returns its exit status.

    ``module`` is a command module with ``define_flags()`` and ``main(argv)``.
    """
    command = importlib.import_module(module)
    with _flags_of_one_call(command.define_flags):
        try:
            return _exit_status(command.main(FLAGS([module, *args])))
        except SystemExit as e:
            return _exit_status(e.code)
        except (flags.Error, app.UsageError) as e:
            print(f"FATAL Flags parsing error: {e}" if isinstance(e, flags.Error)
                  else f"{module}: {e}", file=sys.stderr, flush=True)
            return 1
        except Exception:  # a child would print it and exit with status 1
            traceback.print_exc()
            return 1


def _exit_status(code) -> int:
    """``sys.exit(code)``'s exit status: None -> 0, an int as it is, else (a message) 1,
    the message on stderr."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr, flush=True)
    return 1


def _names_defined_by(define) -> set[str]:
    """The names of the flags ``define()`` defines: it runs on an empty ``FLAGS``, whose
    state (absl keeps all of it in the object's ``__dict__``) is put back after."""
    state = dict(FLAGS.__dict__)
    FLAGS.__dict__.update(flags.FlagValues().__dict__)
    try:
        define()
        return set(FLAGS)
    finally:
        FLAGS.__dict__.clear()
        FLAGS.__dict__.update(state)


@contextlib.contextmanager
def _flags_of_one_call(define):
    """Within the block, ``FLAGS`` holds the flags ``define()`` defines instead of those
    already there under their names; afterwards it is as before (module docstring)."""
    was_parsed = FLAGS.is_parsed()
    verbosity = logging.get_verbosity()
    set_aside = [_take_flag(name) for name in sorted(_names_defined_by(define)) if name in FLAGS]
    before = set(FLAGS)
    try:
        define()
        yield
    finally:
        for name in set(FLAGS) - before:
            delattr(FLAGS, name)
        for entry in set_aside:
            _put_back_flag(*entry)
        if not was_parsed:
            FLAGS.unparse_flags()
        logging.set_verbosity(verbosity)


def _take_flag(name: str):
    """Removes flag ``name`` from ``FLAGS``; returns what ``_put_back_flag`` needs."""
    flag = FLAGS[name]
    module_name = FLAGS.find_module_defining_flag(name)
    module_id = FLAGS.find_module_id_defining_flag(name)
    key_of = [m for m, key_flags in FLAGS.key_flags_by_module_dict().items() if flag in key_flags]
    delattr(FLAGS, name)
    return name, flag, module_name, module_id, key_of


def _put_back_flag(name, flag, module_name, module_id, key_of) -> None:
    """Registers a flag removed by ``_take_flag`` again, under the module that defined it."""
    FLAGS[name] = flag
    if module_name is not None:
        FLAGS.register_flag_by_module(module_name, flag)
    if module_id is not None:
        FLAGS.register_flag_by_module_id(module_id, flag)
    for module in key_of:
        FLAGS.register_key_flag_for_module(module, flag)
