"""Errors that mean "the input is wrong" (a user error, not a bug)."""


class InputError(ValueError):
    """Bad user input: a file, a value or an option. The message is one line for the user.

    The command line turns it into ``microbrdf: <message>`` and exit status 2, with no traceback.
    """
