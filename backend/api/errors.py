"""What every route can answer besides its success, as the OpenAPI document states it: one
table of error responses, each with its body model, that routes pick from."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel


class ErrorDetail(BaseModel):
    """A refusal, in words: the reason and what clears it."""

    detail: str


class ValidationIssue(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    """Invalid input: each issue names the field (`loc`) and the limit (`msg`)."""

    detail: list[ValidationIssue]


_ERRORS: dict[int, tuple[str, type[BaseModel]]] = {
    400: ("Malformed request: the body is not JSON, or nested deeper than 32 levels", ErrorDetail),
    401: ("Missing or wrong bearer token (only when the console has one)", ErrorDetail),
    404: ("No such thing (a move, a run; fault injection on a real board)", ErrorDetail),
    409: (
        "Refused by state: a fault or e-stop (reset first), another console holds control "
        "(take it over), a move under way, or limits that exclude where the stage is",
        ErrorDetail,
    ),
    413: ("Request body larger than 64 KiB", ErrorDetail),
    422: ("Invalid input: names the field and the limit; nothing happened", ValidationErrorBody),
    431: ("Request headers larger than 8 KiB", ErrorDetail),
    503: ("The axis's control loop did not answer in time (it is being replaced)", ErrorDetail),
}
# Every route: the input limits apply before routing, and reads sit behind the token too.
COMMON = (400, 401, 413, 431)


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The `responses=` of a route: COMMON plus the given codes."""
    return {
        code: {"description": _ERRORS[code][0], "model": _ERRORS[code][1]}
        for code in sorted({*COMMON, *codes})
    }
