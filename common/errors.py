"""Errors that mean "the input is wrong" (a user error, not a bug).

Neutral ground: drivers, calibration, the app and the science all raise it, and none of them has
to import another room for it (``estimation.errors.InputError`` is this same class).
"""


class InputError(ValueError):
    """Bad user input: a file, a value or an option. The message is one line for the user.

    The command line turns it into ``microbrdf: <message>`` and exit status 2, with no traceback.
    """
