"""The one exception class of the runtime: its message names the file (or input) and the problem."""


class CnosError(Exception):
    """A user-facing runtime error: bad pack, image, checkpoint, bank or argument."""
