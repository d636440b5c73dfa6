"""Root of the project's exception tree.

It lives in the lowest layer (physics) so that every room can raise and catch the same types
without importing I/O code. ``hil.core.errors`` adds the wire and bus errors below ``HilError``.
"""


class HilError(Exception):
    """Base class of every error this project raises on purpose."""


class ParameterError(HilError, ValueError):
    """A parameter, option or configuration value is invalid (negative mass, NaN, ...)."""


class InvalidInput(HilError, ValueError):
    """A measurement or command is unusable (NaN, inf, out of range): refused, never acted on."""
