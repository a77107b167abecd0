"""The project's own error type: every bad input surfaces as one of these."""


class HandStudioError(ValueError):
    """A file, frame or parameter HandStudio cannot use; the message says which and why."""
