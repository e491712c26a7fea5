"""The one exception type the CLI turns into a one-line message instead of a traceback."""


class AdafuseError(Exception):
    """A problem the user can fix: bad arguments, a malformed file, a missing folder.

    The message must name the file or argument and say what is wrong.
    """
