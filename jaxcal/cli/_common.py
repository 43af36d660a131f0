"""What every ``jaxcal`` command shares: exit statuses, the two error kinds, printing.

A user error (:class:`jaxcal.InputError`, or an unreadable file) prints one line
``jaxcal: error: ...`` on stderr and exits with status 2; a run that computed but gave no usable
result (:class:`RunFailed`) exits with status 1.
"""

from __future__ import annotations

import re
import sys
import warnings
from collections.abc import Callable
from typing import Any

from jaxcal._errors import InputError, JaxcalWarning

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT


class RunFailed(Exception):
    """The computation ran but did not give a usable result (exit status 1)."""


_STAGED = re.compile(r"\.([^/\\\s]+?)\.(?:new|old|tmp)-\d+-[0-9a-f]+")


def unstaged(text: str) -> str:
    """``text`` with every staging or temporary name of :mod:`jaxcal.io.staging`
    (``.OUT.new-<pid>-<token>``, ``.NAME.tmp-…``) replaced by the name it stands for: a message
    names the output where it will be, never the internal staging folder."""
    return _STAGED.sub(r"\1", text)


def say(*parts: Any, file=None) -> None:
    """``print`` to stdout (or ``file``), flushed so that a long run shows its progress."""
    print(*parts, file=file or sys.stdout, flush=True)


def _warning_printer(show: Callable[..., None]) -> Callable[..., None]:
    """``warnings.showwarning`` printing a :class:`jaxcal.JaxcalWarning` as one line
    ``jaxcal: warning: ...`` on stderr (no source line); other warnings go to ``show``."""

    def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
        if issubclass(category, JaxcalWarning):
            say(f"jaxcal: warning: {message}", file=file or sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)

    return show_warning


def run(command: Callable[[Any], int | None], args: Any) -> int:
    """``command(args)`` as an exit status, its errors as one line ``jaxcal: error: ...``.

    No traceback reaches the user: Ctrl-C prints one line (status 130, as a shell reports
    SIGINT), and an unexpected exception prints its type and message with a hint to rerun with
    ``--debug``, which lets it propagate with its traceback (status 1). With ``--strict`` a
    :class:`jaxcal.JaxcalWarning` is raised as an error and ends the run with status 1 and its
    text, before anything is written (:func:`jaxcal.cli._options.strict_check` for the data
    warnings a command finds itself).
    """
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _warning_printer(warnings.showwarning)
            if getattr(args, "strict", False):
                warnings.simplefilter("error", JaxcalWarning)
            status = command(args)
    except JaxcalWarning as exc:  # --strict (or a caller's warnings filter)
        why = " (--strict: a data warning is a failure)" if getattr(args, "strict", False) else ""
        say(f"jaxcal: error: {exc}{why}", file=sys.stderr)
        return EXIT_FAILED
    except (InputError, RunFailed) as exc:
        say(f"jaxcal: error: {unstaged(str(exc))}", file=sys.stderr)
        return EXIT_FAILED if isinstance(exc, RunFailed) else EXIT_USAGE
    except OSError as exc:
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        say(unstaged(f"jaxcal: error:{where} {exc.strerror or exc}"), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        say("jaxcal: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        if getattr(args, "debug", False):
            raise
        say(unstaged(f"jaxcal: error: unexpected {type(exc).__name__}: {exc} (rerun with --debug "
                     "for the traceback)"), file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK if status is None else int(status)
