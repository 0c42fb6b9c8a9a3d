"""Models shared by every resource: errors, pagination."""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

# C0 (with TAB, LF, CR), DEL, C1, and the bidirectional marks, embeddings, overrides and isolates (Unicode TR 9):
# in a label they garble logs and terminals or make a name read differently from what it is (U+202E).
_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")


def no_control_characters(value: str) -> str:
    """``value`` if it holds no control character (see :data:`SafeText`); ``ValueError`` naming the first."""
    found = _CONTROL.search(value)
    if found:
        raise ValueError(f"control character U+{ord(found[0]):04X} at position {found.start()} is not allowed "
                         "(C0, DEL, C1 and bidirectional controls are refused)")
    return value


SafeText = Annotated[str, AfterValidator(no_control_characters)]
"""A one-line text from a client (a label, a reason, a serial number): no control characters."""


class Model(BaseModel):
    """Base of every API model: unknown fields are errors, so a misspelt option never silently falls back."""

    model_config = ConfigDict(extra="forbid")


class FieldError(Model):
    field: str = Field(description="Dotted path of the offending field in the request, e.g. `z_um.step`.")
    message: str = Field(description="What is wrong with it.")


class ErrorResponse(Model):
    """Body of every 4xx/5xx answer."""

    detail: str = Field(description="One line an operator can act on; names the field for validation errors.")
    errors: list[FieldError] = Field(default_factory=list, description="Each invalid field, for forms.")

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{
            "detail": "z_um.step: Input should be greater than 0",
            "errors": [{"field": "z_um.step", "message": "Input should be greater than 0"}],
        }]},
    )


def error_responses(*codes: int) -> dict[int | str, dict]:
    """OpenAPI ``responses=`` entry documenting the given error codes with :class:`ErrorResponse`."""
    meaning = {
        400: "Malformed request (bad header, unreadable upload), or a `Host` header the server does not answer to "
             "(`omm3d serve --allowed-hosts`).",
        401: "No API key, or an unknown or revoked one.",
        403: "The key's role does not allow this.",
        404: "No such resource.",
        409: "Conflict: the hardware is in use by a job, the job is already finished, or an idempotency key was "
             "reused with a different request.",
        411: "An upload without a `Content-Length`.",
        413: "Body larger than the configured limit (1 MiB for JSON, the upload limit for uploads), or a stack "
             "that decodes to more pixels than allowed.",
        422: "Invalid request; `detail` names the field.",
        429: "Too many failed authentications from this client; `Retry-After` says when to try again.",
        502: "A device failed: it refused the command, answered garbage, or its link is lost (`detail` names the "
             "device and command).",
        503: "The instrument is emergency-stopped or not available, or the Dask cluster that processes "
             "(`[processing] address`) cannot run the step.",
        504: "A device did not answer within its timeout.",
        507: "Not enough free space in the data directory for the job or upload (`detail` says how much is free "
             "and needed).",
    }
    if 401 in codes:  # every route with a key is behind the host check, the failed-authentication throttle and
        codes = tuple(sorted({*codes, 400, 413, 429}))  # the body cap
    return {code: {"model": ErrorResponse, "description": meaning[code]} for code in codes}
