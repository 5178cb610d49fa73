"""The one error envelope of the API: every 4xx/5xx answer is JSON

    {"detail": [{"field": "mpc.prediction_horizon", "msg": "...", "allowed": "...", ...}]}

``field`` is the dotted name of the input at fault (``body`` / ``session`` / ``token`` when
no single field is), ``msg`` says what is wrong, ``allowed`` (when known) what would be
accepted. Validation errors take ``allowed`` from pydantic's own error context (``ge``,
``le``, ``expected``, ``min_length``...) or, for a missing or mistyped value, from the
field's declared constraints. Core's ``ConfigError(field, message)`` maps onto the API's
field names here.
"""

from __future__ import annotations

import math
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException


class ApiError(Exception):
    """An answer other than success: status, the field at fault, what and what is allowed."""

    def __init__(
        self,
        status: int,
        field: str,
        msg: str,
        allowed: str | None = None,
        headers: dict[str, str] | None = None,
    ):
        super().__init__(f"{field}: {msg}")
        self.status, self.field, self.msg, self.allowed = status, field, msg, allowed
        self.headers = headers


def FieldError(field: str, msg: str, allowed: str | None = None) -> ApiError:
    """A 422 about one field."""
    return ApiError(422, field, msg, allowed)


def json_safe(x):
    """A copy that JSON can always encode: NaN and inf as strings, unknown objects as repr."""
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)  # "nan", "inf": never a bare NaN in JSON
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    return repr(x)


def envelope(status: int, items: list[dict], headers: dict | None = None) -> JSONResponse:
    return JSONResponse(
        status_code=status, content={"detail": [json_safe(i) for i in items]}, headers=headers
    )


def _g(v) -> str:
    return "..." if v is None else f"{v:g}"


def allowed_from_ctx(ctx: dict | None) -> str | None:
    """The allowed values of a pydantic error, from its context."""
    if not ctx:
        return None
    if "expected" in ctx:
        return f"one of {ctx['expected']}"
    lo = ctx.get("ge", ctx.get("gt"))
    hi = ctx.get("le", ctx.get("lt"))
    if lo is not None or hi is not None:
        left = "(" if "gt" in ctx else "["
        right = ")" if "lt" in ctx else "]"
        return f"a finite number in {left}{_g(lo)}, {_g(hi)}{right}"
    if "min_length" in ctx or "max_length" in ctx:
        n_lo, n_hi = ctx.get("min_length"), ctx.get("max_length")
        if n_lo == n_hi:
            return f"exactly {n_lo} values"
        return f"between {n_lo if n_lo is not None else 0} and {n_hi} values"
    if "pattern" in ctx:
        return f"text matching {ctx['pattern']}"
    return None


def field_constraints(model, path: list) -> str | None:
    """What a field accepts, said from the pydantic model's own declaration along ``path``
    (its type, bounds and length): for a value that is missing or of the wrong type, and
    to give the whole range when pydantic's context names one side only."""
    from pydantic import BaseModel

    node: Any = model
    info = None
    item = False
    for key in path:
        if isinstance(key, int):
            item = True
            continue
        if not (isinstance(node, type) and issubclass(node, BaseModel)):
            return None
        info = node.model_fields.get(key)
        if info is None:
            return None
        node = _inner_model(info.annotation)
    if info is None:
        return None
    return _describe(info.annotation, list(info.metadata), item)


def _describe(annotation, metadata: list, item: bool = False) -> str | None:
    from typing import Annotated, Literal, get_args, get_origin

    import annotated_types as at

    while True:  # unwrap Optional and Annotated
        origin = get_origin(annotation)
        if origin is Annotated:
            annotation, *meta = get_args(annotation)
            for m in meta:
                metadata += list(getattr(m, "metadata", [])) or [m]
            continue
        args = [a for a in get_args(annotation) if a is not type(None)]
        if origin is not None and origin not in (list, Literal) and len(args) == 1:
            annotation = args[0]
            continue
        break
    origin = get_origin(annotation)
    if origin is Literal:
        return "one of " + ", ".join(str(v) for v in get_args(annotation))
    if origin is list:
        (inner,) = get_args(annotation) or (float,)
        each = _describe(inner, [])
        if item:
            return each
        n_lo = next((m.min_length for m in metadata if isinstance(m, at.MinLen)), None)
        n_hi = next((m.max_length for m in metadata if isinstance(m, at.MaxLen)), None)
        count = f"{n_lo}" if n_lo == n_hi else f"{n_lo or 0} to {n_hi}"
        return f"a list of {count} values" + (f", each {each}" if each else "")
    ctx: dict[str, Any] = {}
    for meta in metadata:
        for name, cls in (("ge", at.Ge), ("gt", at.Gt), ("le", at.Le), ("lt", at.Lt)):
            if isinstance(meta, cls):
                ctx[name] = getattr(meta, name)
    if annotation is str:
        n_hi = next((m.max_length for m in metadata if isinstance(m, at.MaxLen)), None)
        pattern = next(
            (getattr(m, "pattern", None) for m in metadata if hasattr(m, "pattern")), None
        )
        text = f"text of at most {n_hi} characters" if n_hi is not None else "text"
        return text + (f" matching {pattern}" if pattern else "")
    what = {int: "an integer", float: "a finite number", bool: "true or false"}
    kind = what.get(annotation)
    if kind is None:
        return None
    if not ctx:
        return kind
    lo = ctx.get("ge", ctx.get("gt"))
    hi = ctx.get("le", ctx.get("lt"))
    left = "(" if "gt" in ctx else "["
    right = ")" if "lt" in ctx else "]"
    return f"{kind} in {left}{_g(lo)}, {_g(hi)}{right}"


def _inner_model(annotation):
    from typing import get_args

    from pydantic import BaseModel

    for arg in (annotation, *get_args(annotation)):
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


def _field_name(loc) -> tuple[str, list]:
    path = [p for p in loc if p not in ("body", "query", "path")]
    text = ""
    for p in path:
        text += f"[{p}]" if isinstance(p, int) else (("." if text else "") + str(p))
    return text or "body", path


async def validation_error_handler(request: Request, exc: RequestValidationError):
    body_field = getattr(request.scope.get("route"), "body_field", None)
    model = None
    if body_field is not None:
        model = _inner_model(getattr(getattr(body_field, "field_info", None), "annotation", None))
    items = []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        name, path = _field_name(loc)
        allowed = None
        if model is not None and loc and loc[0] == "body":
            allowed = field_constraints(model, path)
        if allowed is None:
            allowed = allowed_from_ctx(err.get("ctx"))
        if allowed is None and err.get("type") == "json_invalid":
            allowed = "a JSON object"
        items.append(
            {
                "field": name,
                "loc": loc,
                "msg": err.get("msg"),
                "type": err.get("type"),
                "input": err.get("input"),
                "allowed": allowed,
            }
        )
    return envelope(422, items)


async def api_error_handler(request: Request, exc: ApiError):
    return envelope(
        exc.status,
        [{"field": exc.field, "msg": exc.msg, "allowed": exc.allowed}],
        headers=exc.headers,
    )


async def http_error_handler(request: Request, exc: StarletteHTTPException):
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return envelope(
        exc.status_code,
        [
            {
                "field": "path" if exc.status_code in (404, 405) else "body",
                "msg": detail,
                "allowed": None,
            }
        ],
        headers=getattr(exc, "headers", None),
    )


def install_handlers(app) -> None:
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(ApiError, api_error_handler)
    app.add_exception_handler(StarletteHTTPException, http_error_handler)
