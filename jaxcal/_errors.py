"""Warning and error types of jaxcal."""

from __future__ import annotations


class JaxcalWarning(UserWarning):
    """A warning issued by jaxcal (uninformative data, a fallback was taken, ...)."""


class InputError(ValueError):
    """Invalid user input: the message names the argument, what was expected and what came."""
