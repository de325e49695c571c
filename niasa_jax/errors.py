"""User-facing errors.

Every error that is the user's to fix (a bad parameter, a malformed config, a broken log file) is
raised as :class:`NiasaError` with a one-line message that names the file, field or parameter and
what was expected.  The CLI prints it as ``niasa: error: <message>`` and exits with status 2,
without a traceback.
"""

from __future__ import annotations


class NiasaError(ValueError):
    """An error in user input: message is one line naming what is wrong and what was expected."""


def require(condition: bool, message: str) -> None:
    """Raise :class:`NiasaError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise NiasaError(message)
