"""Secrets kept out of every message: the values to hide, and a log filter that hides them.

A secret is the API token or the broker password, however it was given (an ``ICNN_MPC_*``
variable whose name holds ``TOKEN`` or ``PASSWORD``, or the file such a ``*_FILE`` variable
names). :func:`redact` replaces each in a text by ``***``; :class:`RedactingFilter`, installed
on the root logger's handlers, does the same to every log record, whatever logger wrote it.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import traceback
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import TracebackType

from models.files import read_bounded

ENV_PREFIX = "ICNN_MPC_"
#: a secret file is read up to this many bytes (a token or a password, not a data file)
MAX_SECRET_FILE_BYTES = 4096
MASK = "***"


def _is_secret_name(name: str) -> bool:
    upper = name.upper()
    return upper.startswith(ENV_PREFIX) and ("TOKEN" in upper or "PASSWORD" in upper)


def read_secret_file(path: Path) -> str:
    """The text of a secret file, stripped, read up to :data:`MAX_SECRET_FILE_BYTES` bytes.

    Raises OSError or UnicodeDecodeError as ``open`` and ``decode`` do, and
    :class:`models.files.FileTooLarge` (a ValueError) for what is not a regular file or is
    longer than the bound.
    """
    return read_bounded(path, MAX_SECRET_FILE_BYTES).decode("utf-8").strip()


def secrets_from_environment(environ: Mapping[str, str] | None = None) -> frozenset[str]:
    """Every secret value the environment gives or points at (unreadable files are skipped)."""
    env = os.environ if environ is None else environ
    found: set[str] = set()
    for name, value in env.items():
        if not _is_secret_name(name) or not value:
            continue
        if name.upper().endswith("_FILE"):
            try:
                value = read_secret_file(Path(value))
            except (OSError, UnicodeDecodeError, ValueError):
                continue
        found.add(value.strip())
        found.add(value)
    return frozenset(s for s in found if s)


def redact(text: str, secrets: Iterable[str]) -> str:
    """``text`` with every occurrence of each secret replaced by ``***`` (longest first)."""
    for secret in sorted(set(secrets), key=len, reverse=True):
        if secret:
            text = text.replace(secret, MASK)
    return text


class RedactingFilter(logging.Filter):
    """A handler filter that formats each record's message and hides the secrets in it
    (arguments, exception text and stack included)."""

    def __init__(self, secrets: Iterable[str]) -> None:
        super().__init__()
        self.secrets = frozenset(s for s in secrets if s)

    def filter(self, record: logging.LogRecord) -> bool:
        if not self.secrets:
            return True
        message = record.getMessage()
        if record.exc_info:
            text = logging.Formatter().formatException(record.exc_info)
            record.exc_text = redact(text, self.secrets)
            record.exc_info = None
        if record.stack_info:
            record.stack_info = redact(record.stack_info, self.secrets)
        if record.exc_text:
            record.exc_text = redact(record.exc_text, self.secrets)
        record.msg, record.args = redact(message, self.secrets), None
        return True


def install_log_redaction(secrets: Iterable[str]) -> None:
    """Put a :class:`RedactingFilter` on every handler of the root logger (and on the handlers
    added later through :func:`logging.basicConfig`: call this after it)."""
    log_filter = RedactingFilter(secrets)
    for handler in logging.getLogger().handlers:
        for old in [f for f in handler.filters if isinstance(f, RedactingFilter)]:
            handler.removeFilter(old)
        handler.addFilter(log_filter)


def install_traceback_redaction(secrets: Iterable[str]) -> None:
    """Hide the secrets in the tracebacks Python prints for an uncaught exception, on the main
    thread and on any other."""
    hidden = frozenset(s for s in secrets if s)
    if not hidden:
        return

    def print_redacted(exc_type: type[BaseException], exc: BaseException,
                       tb: TracebackType | None) -> None:
        text = "".join(traceback.format_exception(exc_type, exc, tb))
        sys.stderr.write(redact(text, hidden))

    def thread_hook(args: threading.ExceptHookArgs) -> None:
        if args.exc_value is not None:
            sys.stderr.write(f"Exception in thread {getattr(args.thread, 'name', '?')}:\n")
            print_redacted(args.exc_type, args.exc_value, args.exc_traceback)

    sys.excepthook = print_redacted
    threading.excepthook = thread_hook
