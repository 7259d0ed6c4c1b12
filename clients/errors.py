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


# One class per code the service can answer (service/errors.py, the registry, the adaptation
# intake, the jobs store); tests/clients/test_client.py checks none is missing.


# images and boxes (service/engine.py)
class ImageUndecodable(BadInput):
    """The service answered code 'image_undecodable'."""
    code = "image_undecodable"


class ImageEmpty(BadInput):
    """The service answered code 'image_empty'."""
    code = "image_empty"


class ImageTooLarge(BadInput):
    """The service answered code 'image_too_large'."""
    code = "image_too_large"


class BoxInvalid(BadInput):
    """The service answered code 'box_invalid'."""
    code = "box_invalid"


class BoxOutsideImage(BadInput):
    """The service answered code 'box_outside_image'."""
    code = "box_outside_image"


class ImageTooSmall(BadInput):
    """The service answered code 'image_too_small'."""
    code = "image_too_small"


class BoxTooSmall(BadInput):
    """The service answered code 'box_too_small'."""
    code = "box_too_small"


# requests
class BadRequest(BadInput):
    """The service answered code 'bad_request'."""
    code = "bad_request"


class InvalidRequest(BadInput):
    """The service answered code 'invalid_request'."""
    code = "invalid_request"


class FieldMissing(BadInput):
    """The service answered code 'field_missing'."""
    code = "field_missing"


class InvalidJSON(BadInput):
    """The service answered code 'invalid_json'."""
    code = "invalid_json"


class UnsupportedMediaType(BadInput):
    """The service answered code 'unsupported_media_type'."""
    code = "unsupported_media_type"


class PayloadTooLarge(BadInput):
    """The service answered code 'payload_too_large'."""
    code = "payload_too_large"


class TooManyPairs(BadInput):
    """The service answered code 'too_many_pairs'."""
    code = "too_many_pairs"


class NotAcceptable(BadInput):
    """The service answered code 'not_acceptable'."""
    code = "not_acceptable"


class MethodNotAllowed(BadInput):
    """The service answered code 'method_not_allowed'."""
    code = "method_not_allowed"


# bundles (service/registry.py)
class ArchiveInvalid(BadInput):
    """The service answered code 'archive_invalid'."""
    code = "archive_invalid"


class ArchiveUnsafe(BadInput):
    """The service answered code 'archive_unsafe'."""
    code = "archive_unsafe"


class ArchiveTooLarge(BadInput):
    """The service answered code 'archive_too_large'."""
    code = "archive_too_large"


class BundleInvalid(BadInput):
    """The service answered code 'bundle_invalid'."""
    code = "bundle_invalid"


class BundleNotFound(NotFound):
    """The service answered code 'bundle_not_found'."""
    code = "bundle_not_found"


class BundleExists(Conflict):
    """The service answered code 'bundle_exists'."""
    code = "bundle_exists"


class BundleActive(Conflict):
    """The service answered code 'bundle_active'."""
    code = "bundle_active"


class NoPreviousBundle(Conflict):
    """The service answered code 'no_previous_bundle'."""
    code = "no_previous_bundle"


# adaptations and layout (service/intake.py, service/adaptation.py, jobstore/)
class InvalidLayout(BadInput):
    """The service answered code 'invalid_layout'."""
    code = "invalid_layout"


class InvalidIntrinsics(BadInput):
    """The service answered code 'invalid_intrinsics'."""
    code = "invalid_intrinsics"


class InvalidSettings(BadInput):
    """The service answered code 'invalid_settings'."""
    code = "invalid_settings"


class InvalidSource(BadInput):
    """The service answered code 'invalid_source'."""
    code = "invalid_source"


class InvalidDataset(BadInput):
    """The service answered code 'invalid_dataset'."""
    code = "invalid_dataset"


class PathOutsideData(BadInput):
    """The service answered code 'path_outside_data'."""
    code = "path_outside_data"


class PairsLayout(BadInput):
    """The service answered code 'pairs_layout'."""
    code = "pairs_layout"


class TooFewPairs(BadInput):
    """The service answered code 'too_few_pairs'."""
    code = "too_few_pairs"


class NoRecentPairs(Conflict):
    """The service answered code 'no_recent_pairs'."""
    code = "no_recent_pairs"


class DatasetNotFound(NotFound):
    """The service answered code 'dataset_not_found'."""
    code = "dataset_not_found"


class JobNotFound(NotFound):
    """The service answered code 'job_not_found'."""
    code = "job_not_found"


class LayoutBusy(Conflict):
    """The service answered code 'layout_busy'."""
    code = "layout_busy"


class JobStateConflict(Conflict):
    """The service answered code 'job_state_conflict'."""
    code = "job_state_conflict"


class JobError(Conflict):
    """The service answered code 'job_error'."""
    code = "job_error"


class JobStoreSchema(InternalError):
    """The service answered code 'job_store_schema'."""
    code = "job_store_schema"


# auth
class Unauthorized(AuthError):
    """The service answered code 'unauthorized'."""
    code = "unauthorized"


class Forbidden(AuthError):
    """The service answered code 'forbidden'."""
    code = "forbidden"


class AdminDisabled(AuthError):
    """The service answered code 'admin_disabled'."""
    code = "admin_disabled"


# routes, load, crashes
class RouteNotFound(NotFound):
    """The service answered code 'not_found'."""
    code = "not_found"


class Overloaded(Unavailable):
    """The service answered code 'overloaded'."""
    code = "overloaded"


class NoActiveBundle(Unavailable):
    """The service answered code 'no_active_bundle'."""
    code = "no_active_bundle"


class ServiceUnavailable(Unavailable):
    """The service answered code 'unavailable'."""
    code = "unavailable"


class Internal(InternalError):
    """The service answered code 'internal'."""
    code = "internal"


# code -> class: every class above that names its own code, in the order written.
ERROR_TYPES: dict[str, type[ServiceError]] = {
    cls.code: cls for cls in list(globals().values())
    if isinstance(cls, type) and issubclass(cls, ServiceError) and cls is not ServiceError and "code" in vars(cls)
}
# code -> (class name, base), as ERROR_TYPES.
CODES: dict[str, tuple[str, type[ServiceError]]] = {code: (cls.__name__, cls.__bases__[0])
                                                    for code, cls in ERROR_TYPES.items()}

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
