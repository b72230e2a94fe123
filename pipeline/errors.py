"""The base of the errors that a wrong input raises, and how a command line reports them.

:class:`InputError` is what :class:`pipeline.config.ConfigError` (a config value or a run
folder), :class:`pipeline.datasets.DatasetError` and
:class:`pipeline.envs.UnknownEnvironmentError` derive from: the message names the problem, so
a command line shows the message alone, as argparse does for a bad option, instead of a
traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


class InputError(ValueError):
    """A wrong input (config value, run folder, environment name, dataset), named in the
    message."""


def run_cli(main: Callable[[Sequence[str] | None], T], argv: Sequence[str] | None = None) -> T:
    """Run a command line's ``main(argv)``: an :class:`InputError` ends the program with
    ``PROG: error: MESSAGE`` on stderr and exit code 2; any other error propagates."""
    try:
        return main(argv)
    except InputError as error:
        print(f"{Path(sys.argv[0]).name}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
