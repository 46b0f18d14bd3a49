"""The one base of every error a user can cause: a bad value, file, option or environment.

Each of po4ao's own errors (``ConfigError``, ``LoopModelError``, ``StepFileError``, ``CheckpointError``,
``TelemetryError``, ``WriteError``, ...) is a :class:`UserError` besides the built-in kind it always was (a
``ValueError``, an ``OSError``), so code that caught the built-in still works, and the command line has one way out:
``po4ao`` prints a :class:`UserError` as one line and exits with status 2. Its message names the field, the file or
the option. This module imports nothing: every layer may use it.
"""


class UserError(Exception):
    """Something the user can fix (a value, a file, an option, a folder); the message names it, in one line."""
