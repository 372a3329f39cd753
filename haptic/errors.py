"""Errors the user can fix: printed as one line by the ``haptic`` command, exit status 2."""


class UserError(Exception):
    """A problem the user can fix (bad flag, missing optional dependency, ...)."""
