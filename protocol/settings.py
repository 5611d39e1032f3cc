"""Typed settings shared by every process: one way to read a TOML file, apply dotted overrides and
report a validation error with the field named (``can.port: Input should be ...``)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from protocol.errors import ProtocolError

T = TypeVar("T", bound=BaseModel)


class SettingsError(ProtocolError):
    """A settings file that cannot be read, or a field that is unknown or out of range (named)."""


def describe_validation_error(exc: ValidationError) -> str:
    """Every error of ``exc`` as ``dotted.field: message (got value)``, joined by ``; ``."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ())) or "<root>"
        parts.append(f"{where}: {err.get('msg')} (got {err.get('input')!r})")
    return "; ".join(parts)


def read_toml(text: str, *, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{source} is not valid TOML: {exc}") from exc


def read_toml_file(path: Path) -> dict[str, Any]:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise SettingsError(f"cannot read {path}: {exc}") from exc
    return read_toml(text, source=str(path))


def apply_overrides(data: dict[str, Any], overrides: dict[str, Any] | None) -> dict[str, Any]:
    """Set dotted fields (``{"can.port": 1234}``) in nested settings data, in place; returns it."""
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return data


def validate(model: type[T], data: dict[str, Any], *, what: str) -> T:
    """Validate ``data`` as ``model``; raises :class:`SettingsError` naming every bad field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise SettingsError(f"invalid {what}: {describe_validation_error(exc)}") from exc
