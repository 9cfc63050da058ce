"""Errors raised by the data functions; the API maps them to 4xx answers that name the field."""

from __future__ import annotations


class DataError(ValueError):
    status = 422

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


class Invalid(DataError):
    """A value that is well-formed but not acceptable here (422)."""


class Conflict(DataError):
    """The change contradicts stored data: an overlap, a duplicate, a wrong state (409)."""

    status = 409


class NotFound(DataError):
    """The record does not exist *or the actor may not see it* (404, no existence leak)."""

    status = 404
