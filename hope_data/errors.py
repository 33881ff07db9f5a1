"""The one exception type a user's input can cause."""


class HopeError(Exception):
    """A one-line, user-facing error that names the file and the field at fault."""
