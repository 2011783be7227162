"""The errors a call of the console raises: each a ConsoleError, its message the server's own
text."""

from __future__ import annotations

import json
from typing import Any

import httpx


# --- errors -----------------------------------------------------------------------------------
class ConsoleError(Exception):
    """Anything the console refused or could not do; `status_code` is the HTTP status (None
    when the server was not reached) and the message is the server's text."""

    def __init__(self, message: str, status_code: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.status_code = status_code


class ValidationError(ConsoleError):
    """422: invalid input (NaN, out of the soft limits, wrong type, unknown field). The stage
    did nothing. `field` names the first offending field, `errors` lists them all."""

    def __init__(self, message: str, field: str | None, errors: list[dict[str, Any]]) -> None:
        super().__init__(message, 422)
        self.field = field
        self.errors = errors


class ConflictError(ConsoleError):
    """409: refused by state (fault, e-stop, another client holds the control lease, limits
    that exclude where the stage is)."""


class AuthError(ConsoleError):
    """401: missing or wrong bearer token."""


class NotFoundError(ConsoleError):
    """404: no such move or run (or fault injection asked of a real stage)."""


class MoveFailed(ConsoleError):  # noqa: N818 - the name the interface gives it
    """The move ended without settling: stopped, superseded by another command, or failed
    (fault, e-stop, timeout on the server). `record` is the server's move record."""

    def __init__(self, record: dict[str, Any]) -> None:
        reason = record.get("reason") or "no reason given"
        super().__init__(
            f"move {record.get('move_id')} to {record.get('target_um')} um "
            f"{record.get('status')}: {reason}"
        )
        self.record = record
        self.move_id: str = str(record.get("move_id"))


class MoveTimeout(ConsoleError):  # noqa: N818 - the name the interface gives it
    """The move had not finished within the client's timeout_s. The stage may still be moving:
    call stop() if that matters. `record` is the last move record seen."""

    def __init__(self, record: dict[str, Any], timeout_s: float) -> None:
        super().__init__(
            f"move {record.get('move_id')} to {record.get('target_um')} um not finished "
            f"within {timeout_s:g} s (status {record.get('status')})"
        )
        self.record = record
        self.move_id: str = str(record.get("move_id"))


def _field_of(loc: list[Any]) -> str | None:
    names = [str(part) for part in loc if isinstance(part, str) and part != "body"]
    return names[-1] if names else None


def raise_for_response(response: httpx.Response) -> None:
    """Raise the ConsoleError subclass for a failed response, with the server's message."""
    if response.is_success:
        return
    code = response.status_code
    try:
        detail: Any = response.json().get("detail", response.text)
    except (ValueError, AttributeError):
        detail = response.text
    if code == 422 and isinstance(detail, list):
        errors = [e for e in detail if isinstance(e, dict)]
        parts = []
        for e in errors:
            field = _field_of(list(e.get("loc", [])))
            msg = str(e.get("msg", ""))
            # The service's own messages already start with the field's name.
            parts.append(msg if field is None or msg.startswith(f"{field}:") else f"{field}: {msg}")
        first = _field_of(list(errors[0].get("loc", []))) if errors else None
        raise ValidationError("; ".join(parts) or response.text, first, errors)
    message = detail if isinstance(detail, str) else json.dumps(detail)
    if code == 422:
        raise ValidationError(message, None, [])
    kinds: dict[int, type[ConsoleError]] = {401: AuthError, 404: NotFoundError, 409: ConflictError}
    raise kinds.get(code, ConsoleError)(message, code)
