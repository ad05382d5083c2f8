"""User mistakes, and how the `fsd` and `fsd-service` command lines report them (issue 26, point 6).

A mistake in what the user asked for (a missing or unreadable file, a bad option value) is not a bug: the
command lines print it as ONE line on stderr, ``<prog> <subcommand>: <message>``, and exit with status 2,
the status argparse gives a bad command line. Anything else is a bug and keeps its traceback.

What counts as a user mistake (``user_mistake_message``):

* ``UserError``, raised where a value from the command line is checked or used (score thresholds, the
  device, a checkpoint or point file that cannot be read);
* ``SystemExit`` with a message, the library's checks of option values (``raise SystemExit("--steps
  ...")`` in fsd.tasks);
* a path that is missing, unreadable or of the wrong kind (``FileNotFoundError``, ``PermissionError``,
  ``IsADirectoryError``, ``NotADirectoryError``): every path these commands open is one the user named
  (an input, a checkpoint, an output folder) or one found under it;
* for ``fsd-service``, its ``StartupError`` (service.settings), passed as ``extra``.

The parser class ``Parser`` makes argparse's own errors one line too (``fsd detect: the following
arguments are required: --input (fsd detect --help: usage)``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import NoReturn

#: Exit status of a user mistake (the one argparse gives a bad command line).
EXIT_USAGE = 2


class UserError(ValueError):
    """A value the user gave (a path, an option) cannot be used; the message says which and why.

    A ValueError, so library callers that catch ValueError for bad input keep working."""


#: Exceptions about a path the user named: always a user mistake in these command lines.
PATH_ERRORS: tuple[type[OSError], ...] = (
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
)


def one_line(text: str) -> str:
    """A message on one line: its lines stripped and joined with '; ' after the first."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    if not lines:
        return "error"
    return lines[0] + (" " + "; ".join(lines[1:]) if len(lines) > 1 else "")


def user_mistake_message(exc: BaseException, extra: tuple[type[BaseException], ...] = ()) -> str | None:
    """The one-line message of a user mistake, or None when ``exc`` is not one (a bug: let it raise)."""
    if isinstance(exc, SystemExit):
        return one_line(exc.code) if isinstance(exc.code, str) else None
    if isinstance(exc, PATH_ERRORS) and exc.filename is not None:  # raised by open() and friends
        return f"{exc.filename}: {exc.strerror or exc}"
    if isinstance(exc, (UserError, *PATH_ERRORS, *extra)):
        return one_line(str(exc)) or type(exc).__name__
    return None


def run_reporting(prog: str, command: Callable[[], int], extra: tuple[type[BaseException], ...] = ()) -> int:
    """``command()``; a user mistake it raises is printed as ``<prog>: <message>`` and gives EXIT_USAGE."""
    try:
        return command()
    except (SystemExit, Exception) as exc:
        message = user_mistake_message(exc, extra)
        if message is None:
            raise
        print(f"{prog}: {message}", file=sys.stderr)
        return EXIT_USAGE


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (``<prog>: <message> (<prog> --help: usage)``)
    with exit status 2; its subparsers are Parsers too."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {one_line(message)} ({self.prog} --help: usage)\n")


def check_device(device: str) -> None:
    """UserError unless ``device`` names a torch device this machine has (cpu, cuda[:N], mps)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise UserError(f"--device {device!r} is not a torch device: use cpu, cuda, cuda:N or mps") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
            raise UserError(
                f"--device {device}: no CUDA GPU is available here (torch {torch.__version__}, {build}); "
                "use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UserError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"--device {device}: MPS is not available here; use --device cpu")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise UserError(f"--device {device}: only cpu, cuda[:N] and mps are supported")
