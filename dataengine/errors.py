"""Errors that are the user's to fix: the CLI prints them as one line and exits non-zero."""


class UserError(Exception):
    """Bad input or an impossible request. The message names the file and the problem."""


class SceneError(UserError):
    """A scene that cannot be used. Generation skips it (with a warning) when others are fine."""
