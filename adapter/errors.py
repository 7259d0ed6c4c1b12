"""The adapter's own error types: bad input a user can fix (a file, a setting, a data set),
as opposed to a bug. `python -m adapter` turns every one of them into one line
`error: ...` on stderr and exit status 1 (adapter/__main__.py); anything else keeps its
traceback. Messages name the file or setting and say what to do.

The data loaders' `DataError` (adapter.data) is an AdapterError too, and so is a model
bundle's `BundleError` at the command line (handpose.bundle: the shared, torch-free side
cannot derive from this module)."""

from __future__ import annotations


class AdapterError(ValueError):
    """Base of the adapter's user-facing errors (a ValueError: bad input, not a bug)."""


class CheckpointError(AdapterError):
    """A checkpoint file that cannot be used: unreadable, foreign, or of the wrong trunk."""


class ConfigError(AdapterError):
    """A setting out of range, or settings that do not fit the data (fewer items than a batch)."""


class StaleStateError(AdapterError):
    """A resumable state in --out that was made from another pre-trained model or config."""


class RigError(AdapterError):
    """A rig file that is missing or does not follow the schema (adapter.data.rig); the
    message names it."""


class PlacementError(AdapterError):
    """No placement of the synthetic hand inside every camera's view was found
    (adapter.data.scenes): the rig's cameras do not look at the hand's working volume."""


class JobFailed(AdapterError):
    """A re-adaptation job that cannot go on (adapter/worker.py); ``code`` is machine-readable
    (kept in the job's error as "code: message")."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


class TrainingError(AdapterError, FloatingPointError):
    """A run that cannot go on: non-finite predictions, or an epoch without one finite step.
    The last saved state is named in the message."""


def user_errors() -> tuple[type[Exception], ...]:
    """The exception types the command line reports as one line (the loaders' DataError
    among them: it is an AdapterError; and handpose.bundle.BundleError, a bundle that
    cannot be written or read)."""
    from handpose.bundle import BundleError

    return (AdapterError, BundleError)
