"""The reward language's own error type."""

from __future__ import annotations


class RewardError(ValueError):
    """A malformed tree, expression, edit or file.

    :param message: what is wrong, in words a user can act on.
    :param position: for text, the 0-based character offset where the problem starts.
    :param expected: for text, what the parser expected at ``position``.
    """

    def __init__(self, message: str, *, position: int | None = None, expected: str | None = None) -> None:
        self.message = message
        self.position = position
        self.expected = expected
        text = message
        if position is not None:
            text = f"{message} at position {position}"
            if expected:
                text += f" (expected {expected})"
        super().__init__(text)
