"""The one exception type for bad user input."""


class InputError(Exception):
    """Bad input from the user: the message names the problem and the fix.

    The CLI prints it as a single line and exits with code 2; library callers can catch it.
    """
