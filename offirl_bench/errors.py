"""The one error type that the command line turns into a single line and exit code 2."""


class UserError(Exception):
    """A problem with what the user asked for (a bad name, file or value), not a bug."""
