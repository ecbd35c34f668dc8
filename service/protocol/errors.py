"""The one sentence a pydantic validation error becomes, for the HTTP answer, the Zenoh error reply and a client
that checks its own request before sending it."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from service.protocol.schemas import ActRequest


def validation_message(
    errors: list[Any], model: type[BaseModel] | None = None, prefix: tuple[str, ...] = ()
) -> str:
    """One sentence from pydantic's errors: where (without the 'body' prefix) and what. `model` is the schema
    that refused the input (an unknown field's sentence lists its fields; default ActRequest); `prefix` is
    where that input sits in the request (e.g. KServe's ("parameters",))."""
    first = errors[0]
    own = [str(p) for p in first.get("loc", ()) if p != "body"]
    loc = [*prefix, *own]
    msg = str(first.get("msg", "invalid value")).removeprefix("Value error, ")
    if first.get("type") == "json_invalid":
        return "the request is not valid JSON; send a JSON object"
    if model is None:
        model = ActRequest
    if first.get("type") == "missing" and loc:
        return f"{'.'.join(loc)} is required"
    if first.get("type") == "missing":  # the body itself: an empty request
        required = [name for name, field in model.model_fields.items() if field.is_required()]
        return f"the request is empty; send a JSON object with {', '.join(required)}"
    if first.get("type") == "extra_forbidden" and loc:
        return f"unknown field {'.'.join(loc)!r}; allowed fields are {', '.join(_wire_order(model))}"
    if not loc and first.get("type") in ("model_attributes_type", "dict_type"):
        return "the request body must be a JSON object; send it with Content-Type: application/json"
    where = ".".join(loc)
    # Messages from our own validators already name the field.
    return f"{where}: {msg}" if where and not (own and msg.startswith(own[0])) else msg


def _wire_order(model: type[BaseModel]) -> list[str]:
    """A schema's fields, its own (e.g. observations) before the inherited sampler settings."""
    names = list(model.model_fields)
    inherited = [n for base in model.__mro__[1:] for n in getattr(base, "model_fields", {}) or {}]
    return [n for n in names if n not in inherited] + [n for n in names if n in inherited]
