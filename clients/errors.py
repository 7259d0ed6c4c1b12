"""One exception type per error code of the service (its body: {"error": {"code", "message",
"field"}}), grouped under a few bases a caller can catch at once:

    ClientError                      anything this client raises
    ├── LocalInputError              refused here, before any request: a local file or argument (.code)
    │   ├── LocalFileNotFound        an image, archive or JSON file that is not there (also FileNotFoundError)
    │   ├── LocalFileUnreadable      a path that is a folder where a file is wanted, or unreadable
    │   ├── NotAFolderOfPairs        a folder without view1/ and view2/ holding images of the same names
    │   └── InvalidArgument          a box that is not 4 numbers, settings that are not a JSON object, ...
    ├── Unreachable                  no connection / timed out (the service is down or elsewhere)
    └── ServiceError                 the service answered 4xx/5xx; .status .code .message .field
        ├── BadInput                 an image, box, field or body the service refused (400/413/415/422)
        ├── AuthError                admin token missing / wrong / the service has none (401/403)
        ├── NotFound                 a bundle, job, data set or route that is not there (404)
        ├── Conflict                 the state forbids it now (409)
        ├── Unavailable              overloaded or no bundle loaded (503); .retry_after_s
        └── InternalError            a bug on the service side (500)

`error_for(status, body)` picks the class by code (an unknown code: by status). A
LocalInputError is also a ValueError (LocalFileNotFound also a FileNotFoundError), so code
written against the built-in errors keeps working; the command line exits 2 for it."""

from __future__ import annotations

from typing import Any


class ClientError(Exception):
    """Everything this client raises."""


class LocalInputError(ClientError, ValueError):
    """Refused by the client before sending: a local file or argument it cannot use; `code`
    names which (the service's codes never start with ``local_``), `path` the file if any."""

    code = "local_input"

    def __init__(self, message: str, path: str | None = None):
        super().__init__(f"{self.code}: {message}")
        self.message, self.path = message, path


class LocalFileNotFound(LocalInputError, FileNotFoundError):
    """An image, archive or JSON file that is not there."""

    code = "local_file_not_found"


class LocalFileUnreadable(LocalInputError):
    """A path that is a folder where a file is wanted, or a file that cannot be read."""

    code = "local_file_unreadable"


class NotAFolderOfPairs(LocalInputError):
    """A folder given as pairs without view1/ and view2/ holding images of the same names."""

    code = "local_not_pairs"


class InvalidArgument(LocalInputError):
    """An argument the client cannot send as given (a box of 3 numbers, settings not a JSON object)."""

    code = "local_invalid_argument"


class Unreachable(ClientError):
    """No answer: connection refused, DNS, or the timeout passed."""

    def __init__(self, url: str, reason: str):
        super().__init__(f"service not reachable at {url}: {reason}")
        self.url, self.reason = url, reason


class ServiceError(ClientError):
    """The service answered with an error body."""

    code = "error"

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 retry_after_s: float | None = None):
        super().__init__(f"{code}: {message}" + (f" (field {field})" if field else ""))
        self.status, self.code, self.message, self.field = status, code, message, field
        self.retry_after_s = retry_after_s


class BadInput(ServiceError):
    """The request was refused as it is (fix the image, box, field or body)."""


class AuthError(ServiceError):
    """The admin token is missing or wrong, or the service has none set."""


class NotFound(ServiceError):
    """What the request names is not there."""


class Conflict(ServiceError):
    """The state forbids it now (the active bundle, a busy layout, a finished job)."""


class Unavailable(ServiceError):
    """Overloaded or no bundle loaded; `retry_after_s` is the service's hint."""


class InternalError(ServiceError):
    """A bug on the service side: its log says more."""


# code -> (class name, base). Every code the service can answer (service/errors.py, the
# registry, the adaptation intake, the jobs store); tests/test_clients.py checks it is complete.
CODES: dict[str, tuple[str, type[ServiceError]]] = {
    # images and boxes (service/engine.py)
    "image_undecodable": ("ImageUndecodable", BadInput),
    "image_empty": ("ImageEmpty", BadInput),
    "image_too_large": ("ImageTooLarge", BadInput),
    "box_invalid": ("BoxInvalid", BadInput),
    "box_outside_image": ("BoxOutsideImage", BadInput),
    "image_too_small": ("ImageTooSmall", BadInput),
    "box_too_small": ("BoxTooSmall", BadInput),
    # requests
    "bad_request": ("BadRequest", BadInput),
    "invalid_request": ("InvalidRequest", BadInput),
    "field_missing": ("FieldMissing", BadInput),
    "invalid_json": ("InvalidJSON", BadInput),
    "unsupported_media_type": ("UnsupportedMediaType", BadInput),
    "payload_too_large": ("PayloadTooLarge", BadInput),
    "too_many_pairs": ("TooManyPairs", BadInput),
    "not_acceptable": ("NotAcceptable", BadInput),
    "method_not_allowed": ("MethodNotAllowed", BadInput),
    # bundles (service/registry.py)
    "archive_invalid": ("ArchiveInvalid", BadInput),
    "archive_unsafe": ("ArchiveUnsafe", BadInput),
    "archive_too_large": ("ArchiveTooLarge", BadInput),
    "bundle_invalid": ("BundleInvalid", BadInput),
    "bundle_not_found": ("BundleNotFound", NotFound),
    "bundle_exists": ("BundleExists", Conflict),
    "bundle_active": ("BundleActive", Conflict),
    "no_previous_bundle": ("NoPreviousBundle", Conflict),
    # adaptations and layout (service/adaptation.py, service/jobs.py)
    "invalid_layout": ("InvalidLayout", BadInput),
    "invalid_intrinsics": ("InvalidIntrinsics", BadInput),
    "invalid_settings": ("InvalidSettings", BadInput),
    "invalid_source": ("InvalidSource", BadInput),
    "invalid_dataset": ("InvalidDataset", BadInput),
    "path_outside_data": ("PathOutsideData", BadInput),
    "pairs_layout": ("PairsLayout", BadInput),
    "too_few_pairs": ("TooFewPairs", BadInput),
    "no_recent_pairs": ("NoRecentPairs", Conflict),
    "dataset_not_found": ("DatasetNotFound", NotFound),
    "job_not_found": ("JobNotFound", NotFound),
    "layout_busy": ("LayoutBusy", Conflict),
    "job_state_conflict": ("JobStateConflict", Conflict),
    "job_error": ("JobError", Conflict),
    "job_store_schema": ("JobStoreSchema", InternalError),
    # auth
    "unauthorized": ("Unauthorized", AuthError),
    "forbidden": ("Forbidden", AuthError),
    "admin_disabled": ("AdminDisabled", AuthError),
    # routes, load, crashes
    "not_found": ("RouteNotFound", NotFound),
    "overloaded": ("Overloaded", Unavailable),
    "no_active_bundle": ("NoActiveBundle", Unavailable),
    "unavailable": ("ServiceUnavailable", Unavailable),
    "internal": ("Internal", InternalError),
}

# One class per code, made from the table (a module constant, like the table itself).
ERROR_TYPES: dict[str, type[ServiceError]] = {
    code: type(name, (base,), {"code": code, "__doc__": f"The service answered code {code!r}.",
                               "__module__": __name__})
    for code, (name, base) in CODES.items()
}
globals().update({cls.__name__: cls for cls in ERROR_TYPES.values()})

_BY_STATUS: dict[int, type[ServiceError]] = {400: BadInput, 401: AuthError, 403: AuthError, 404: NotFound,
                                             409: Conflict, 413: BadInput, 415: BadInput, 422: BadInput,
                                             500: InternalError, 503: Unavailable}


def error_for(status: int, body: Any, retry_after_s: float | None = None) -> ServiceError:
    """The exception for an error answer: by its code, else by its status."""
    err = body.get("error") if isinstance(body, dict) else None
    if not isinstance(err, dict):
        text = str(body)[:200] if body else "no error body"
        cls = _BY_STATUS.get(status, InternalError if status >= 500 else ServiceError)
        return cls(status, "error", f"HTTP {status}: {text}", None, retry_after_s)
    code = str(err.get("code", "error"))
    cls = ERROR_TYPES.get(code) or _BY_STATUS.get(status, InternalError if status >= 500 else ServiceError)
    return cls(status, code, str(err.get("message", "")), err.get("field"), retry_after_s)
