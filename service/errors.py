"""Error answers of the service and the checks that raise them (shared by HTTP and gRPC)."""

from __future__ import annotations

import hmac

from koopline.service.contracts import ErrorBody

__all__ = ["ServiceError", "check_bearer", "pydantic_error"]


class ServiceError(Exception):
    """An error answer: HTTP `status`, a machine `code`, a message naming the field/stage."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None, *,
                 stage: int | None = None, expected_stage: int | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.body = ErrorBody(error=code, message=message, field=field, stage=stage,
                              expected_stage=expected_stage)

    @property
    def code(self) -> str:
        return self.body.error


def check_bearer(header: str | None, allowed: list[str], *, field: str,
                 what: str = "the bearer token is not accepted") -> None:
    """Accept ``Bearer <token>`` if the token is one of `allowed` (constant-time compare).

    401 when the credentials are missing or malformed, 403 when they are not accepted here;
    an empty `allowed` means the operation is disabled (403 ``admin_disabled``).
    """
    if not header:
        raise ServiceError(401, "missing_token",
                           f"missing {field}: send '{field}: Bearer <token>'", field=field)
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise ServiceError(401, "malformed_token", f"{field} must be 'Bearer <token>'",
                           field=field)
    if not allowed:
        raise ServiceError(403, "admin_disabled",
                           "model activation is disabled: KOOPLINE_ADMIN_TOKEN is not set",
                           field=field)
    ok = False
    for t in allowed:  # compare with every token, each in constant time
        ok |= hmac.compare_digest(token.encode(), t.encode())
    if not ok:
        raise ServiceError(403, "invalid_token", what, field=field)


_TYPE_CODES = {
    "finite_number": "not_finite",
    "missing": "missing_field",
    "extra_forbidden": "unknown_field",
    "json_invalid": "invalid_json",
    "string_pattern_mismatch": "invalid_id",
    "float_type": "wrong_type",
    "float_parsing": "wrong_type",
    "int_type": "wrong_type",
    "int_parsing": "wrong_type",
    "dict_type": "wrong_type",
    "string_type": "wrong_type",
    "timezone_aware": "invalid_timestamp",
    "datetime_parsing": "invalid_timestamp",
    "datetime_from_date_parsing": "invalid_timestamp",
    "datetime_type": "invalid_timestamp",
}


def pydantic_error(errors: list[dict], *, where: str = "body") -> dict:
    """``ServiceError`` keyword arguments (code, message, field) for pydantic's first error."""
    err = errors[0]
    loc = [str(p) for p in err.get("loc", ())]
    if err.get("type") == "json_invalid":
        loc = []
    field = ".".join(p for p in loc if p != "[key]") or None
    code = _TYPE_CODES.get(err.get("type", ""), "invalid_request")
    msg = err.get("msg", "invalid request")
    if field is None and where == "body" and err.get("type") in ("missing", "json_invalid") \
            and not err.get("input"):
        msg, code = "the request body is missing or empty (send a JSON object)", "missing_body"
    text = f"{field}: {msg}" if field else msg
    if code == "not_finite":
        text += " (NaN and ±Infinity are not measurements)"
    if field == "k" and where == "path":
        code = "unknown_stage"
    return {"code": code, "message": text, "field": field}
