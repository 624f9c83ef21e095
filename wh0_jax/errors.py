"""The base of the errors the project raises on purpose, and how the `wh0` CLI tells them from bugs."""
from __future__ import annotations

import linecache
import types


class Wh0Error(Exception):
    """An error in what the user gave (a dataset, run directory, checkpoint, artifact, config or value); its
    message names the offending file, field or value. `wh0` prints it as one line, without a traceback."""


def raised_on_purpose(e: BaseException) -> bool:
    """Whether e is an error the project raises on purpose rather than a bug.

    A Wh0Error is; so is an OSError (a missing file, no permission, a full disk: its message names the path);
    so is any other exception (a ValueError, KeyError, ...) raised by a `raise` statement in the project's own
    code, the way its modules report bad input. An AssertionError, or an exception raised inside a library or
    by an operation (a failed lookup, a wrong type), is a bug.
    """
    if isinstance(e, (Wh0Error, OSError)):
        return True
    if isinstance(e, AssertionError) or not isinstance(e, Exception):
        return False
    tb: types.TracebackType | None = e.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    frame = tb.tb_frame
    if not str(frame.f_globals.get("__name__", "")).startswith("wh0_jax"):
        return False
    return linecache.getline(frame.f_code.co_filename, tb.tb_lineno).lstrip().startswith("raise")


def message(e: BaseException) -> str:
    """The one line the CLI prints for e (a KeyError's message without the quotes str() adds)."""
    if isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        return e.args[0]
    return str(e) or type(e).__name__
