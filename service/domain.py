"""The one shape of the service's domain errors: a machine-readable `code`, a one-line
`message`, and the request `field` it is about (None: about no one field). The domain never
knows HTTP: service/errors.py alone maps codes to statuses."""

from __future__ import annotations


class DomainError(Exception):
    """A refusal of the service's domain (an image, a bundle, an archive, a job's intake)."""

    def __init__(self, code: str, message: str, field: str | None = None):
        super().__init__(message)
        self.code, self.message, self.field = code, message, field
