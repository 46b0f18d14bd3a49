"""The loop layer's errors (a :class:`~po4ao.errors.UserError` each): its own module, so that the grid, the model
and the model's files all raise them without importing one another."""

from __future__ import annotations

from po4ao.errors import UserError


class GridError(UserError, ValueError):
    """A mask or a set of actuator positions does not make a grid (the message names the argument)."""


class LoopModelError(UserError, ValueError):
    """A loop model's field (or file) is missing, of the wrong shape or not finite; the message names it."""
