"""Exceptions raised on bad input.

Every error about user data derives from :class:`InputError`, so that the CLI
can print it as one clear line and exit non-zero without a traceback.
"""

from __future__ import annotations

__all__ = ["InputError", "DataError", "ModelFileError"]


class InputError(ValueError):
    """Bad input given by the user (data, options, files)."""


class DataError(InputError):
    """A data file or array that cannot be used: names the file, row and modality where known."""

    def __init__(self, message: str, *, path=None, row=None, modality=None):
        where = []
        if path is not None:
            where.append(f"file {path}")
        if row is not None:
            where.append(f"row {row}")
        if modality is not None:
            where.append(f"modality {modality!r}")
        prefix = (", ".join(where) + ": ") if where else ""
        super().__init__(prefix + message)
        self.path = path
        self.row = row
        self.modality = modality


class ModelFileError(InputError):
    """A model file that cannot be read (missing, corrupt, or of an unknown format version)."""
