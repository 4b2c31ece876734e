"""Errors that mean "the input is wrong" (a user error, not a bug): :class:`InputError`, defined
in the neutral :mod:`common.errors` and re-exported here (the same class)."""

from common.errors import InputError

__all__ = ["InputError"]
