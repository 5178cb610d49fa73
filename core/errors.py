"""The engine's one error type for a bad setting: which field, and what is wrong with it."""

from __future__ import annotations


class ConfigError(ValueError):
    """A setting the engine refuses: ``field`` is its dotted name in core's terms
    (``prediction_horizon``, ``pid.kp``, ``start``, ``target``), ``message`` says what is
    wrong; ``others`` lists further problems found at once. ``str()`` reads
    ``"field: message"`` (a ValueError, so callers that only catch that still work)."""

    def __init__(self, field: str, message: str, others: tuple[ConfigError, ...] = ()):
        self.field = field
        self.message = message
        self.others = tuple(others)
        super().__init__(field, message, self.others)  # args as given: it pickles

    def __str__(self) -> str:
        text = f"{self.field}: {self.message}"
        if self.others:
            text += "; " + "; ".join(str(o) for o in self.others)
        return text
