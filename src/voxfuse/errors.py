"""The one exception type users see: its message names the file (or value) and the problem."""


class VoxfuseError(Exception):
    """A problem with the user's input or environment, reported as one line without a traceback."""
