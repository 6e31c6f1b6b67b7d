"""Typed exceptions raised by apekit.

Every data error names *where* the problem is: the file, the record inside it (a scenario id,
a TFRecord index, a track id) and the field, so that a user can find the bad input without a
debugger. Messages are one line so ``apekit data inspect`` can print them as they are.
"""

from __future__ import annotations

from typing import Optional


class ApekitError(Exception):
    """Base class of every error apekit raises on purpose."""


class DataError(ApekitError, ValueError):
    """Bad or unreadable scenario data.

    Args:
        message: what is wrong, in one line.
        file: the file (or directory) the data came from.
        record: the record inside the file (scenario id, TFRecord index, track id, ...).
        field: the field or key that is wrong (``tracks.<id>.state.position``, ...).
    """

    def __init__(
        self,
        message: str,
        *,
        file: Optional[str] = None,
        record: Optional[str] = None,
        field: Optional[str] = None,
    ) -> None:
        self.message = message
        self.file = None if file is None else str(file)
        self.record = None if record is None else str(record)
        self.field = field
        super().__init__(self._render())

    def _render(self) -> str:
        where = []
        if self.file is not None:
            where.append(f"file {self.file}")
        if self.record is not None:
            where.append(f"record {self.record}")
        if self.field is not None:
            where.append(f"field {self.field}")
        return f"{self.message} ({', '.join(where)})" if where else self.message

    def located(self, *, file=None, record=None, field=None) -> "DataError":
        """Return a copy of this error with missing location parts filled in."""
        return type(self)(
            self.message,
            file=self.file if self.file is not None else file,
            record=self.record if self.record is not None else record,
            field=self.field if self.field is not None else field,
        )


class CorruptFileError(DataError):
    """A file is truncated, fails a checksum or cannot be decoded."""


class UnsafePickleError(DataError):
    """A pickle asks for a global outside the allow-list."""


class MissingFieldError(DataError):
    """A required key or field is absent."""


class InvalidValueError(DataError):
    """A field has the wrong shape, dtype or a non-finite value where one is required."""


class EmptyTrackError(InvalidValueError):
    """A track has no valid step."""


class LimitExceededError(InvalidValueError):
    """A size, count or value from the data exceeds a documented bound (``apekit.data.bounds``);
    raised *before* anything of that size is allocated."""


class NoEligibleAgentError(DataError):
    """A scenario has no agent the sample builder can centre a sample on."""


class UnknownMapFeatureError(DataError):
    """A map feature has a type apekit does not know."""


class UnknownSourceError(DataError):
    """No registered reader recognises a path."""


class CacheError(ApekitError):
    """A sample cache is missing, stale or of another format version."""


class NotFittedError(ApekitError, ValueError):
    """A fitted state (a calibrated threshold, intention points, ...) is used before fitting."""


class PluginError(ApekitError):
    """A plugin failed to load or registered something invalid; the message names the plugin."""


class UnknownPluginError(PluginError, LookupError):
    """No registered expert or router has the requested name."""


class CheckpointError(ApekitError):
    """A checkpoint cannot be read or does not match the model."""


class ConfigError(ApekitError, ValueError):
    """A run configuration (``apekit train --config``, ``--set``) is missing, unreadable, names an
    unknown key or holds a value of the wrong type; the message names the file and the key."""
