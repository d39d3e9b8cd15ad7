"""Bad input, told apart from bugs: the library's input errors share `InputError`, so the command lines can
print their message as one line (`train.py: error: ...`, exit status 2) while anything else keeps its traceback.

Each error class also keeps its older base (`ValueError`, `RuntimeError`, ...), so existing `except` clauses
still catch it.
"""

from __future__ import annotations

import sys
from pathlib import Path


class InputError(Exception):
    """An input (a file, a folder, a flag, a config field) is wrong; the message names it and what was expected."""


class ConfigError(InputError, ValueError):
    """A config field, preset, task or camera name that cannot work."""


def run_main(main, argv=None) -> int:
    """`main(argv)`, with an `InputError` ending the program as `PROG: error: MESSAGE` on stderr, status 2."""
    try:
        return main(argv)
    except InputError as e:
        print(f"{Path(sys.argv[0]).name}: error: {e}", file=sys.stderr)
        return 2
