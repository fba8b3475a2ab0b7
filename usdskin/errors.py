"""Errors a user can cause, each with the exit code the CLI returns for it.

Every message is one line that names the file, prim or frame at fault, so that a
farm log read at 3 a.m. says what is wrong without a traceback.
"""

from __future__ import annotations

#: Exit codes of the ``usdskin`` command (documented in the README).
EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2
EXIT_SHOT = 3
EXIT_MEDIA = 4
EXIT_OUTPUT = 5
EXIT_INTERRUPTED = 130


class UsdSkinError(Exception):
    """Base of every error caused by the input, not by a bug; ``exit_code`` is its CLI status."""

    exit_code = EXIT_INTERNAL


class UsageError(UsdSkinError):
    """A command-line value or configuration value out of its range."""

    exit_code = EXIT_USAGE


class ShotError(UsdSkinError):
    """The shot layer breaks the shot contract (missing prim, wrong type, bad mesh...)."""

    exit_code = EXIT_SHOT


class MediaError(UsdSkinError):
    """A plate or texture is missing, unreadable or inconsistent."""

    exit_code = EXIT_MEDIA


class OutputError(UsdSkinError):
    """The output cannot be written where it was asked for."""

    exit_code = EXIT_OUTPUT
