"""What the command lines share: running a parsed sub-command with the project's exit statuses."""

from __future__ import annotations

import argparse
import os
import sys

#: The distribution whose metadata holds the version every command line reports.
DISTRIBUTION = "csm"


def version() -> str:
    """The installed csm's version, from its package metadata (``unknown`` when it is not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed(DISTRIBUTION)
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def add_version(p: argparse.ArgumentParser) -> None:
    """Give ``p`` a ``--version`` that prints the program's name and csm's version, then exits 0."""
    p.add_argument("--version", action="version", version=f"%(prog)s {version()}")


def run(p: argparse.ArgumentParser, argv: list[str] | None, errors: tuple[type[BaseException], ...]) -> int:
    """Parse ``argv`` and run the chosen sub-command (``args.func``).

    Exit statuses: the command's own; 2 for one of ``errors`` (printed as ``error: ...``) or a bad
    argument; 130 on Ctrl-C; 141 when the output pipe closes early.
    """
    args = p.parse_args(argv)
    try:
        return args.func(args)
    except argparse.ArgumentTypeError as e:
        p.error(str(e))
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into head and the like
        sys.stdout = open(os.devnull, "w")  # keeps the interpreter from failing at exit
        return 141
    return 2
