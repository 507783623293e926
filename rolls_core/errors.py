"""The one project exception type for errors a user can cause."""


class RollsError(Exception):
    """A user-facing error: bad bag, bad cloud, bad YAML, missing or foreign checkpoint.

    The message names the input and what is wrong; the CLI prints it on one line and exits
    non-zero.
    """
