"""Exceptions raised by wm_casadi.

A :class:`ConfigError` is a problem with user input (a config file, a
``--set`` override, a parameter value). The CLI prints its message on one
line and exits with code 2 without writing anything.
"""


class ConfigError(ValueError):
    """Invalid user input; the message names the offending key and the allowed range."""


class ConvergenceError(RuntimeError):
    """A solver did not converge; carries whatever partial result was computed."""

    def __init__(self, message, partial=None):
        super().__init__(message)
        self.partial = partial
