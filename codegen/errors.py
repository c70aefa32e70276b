"""robofmu.codegen errors: the one exception family that every stage raises for bad user input."""


class RobofmuError(Exception):
    """Base class of every error robofmu raises on purpose."""


class ModelError(RobofmuError, ValueError):
    """A robot, controller or signal definition is invalid; the message names the field and value."""

    def __init__(self, field: str, value, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{field} = {value!r}: {reason}")
