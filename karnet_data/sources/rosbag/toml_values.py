"""Typed values of a TOML table: each reader checks one key's type, never coerces.

`required = "false"` is a string, not a boolean, and `topics = "/imu"` is not a list: a value of the
wrong type is one ConfigError naming the file (`where`), the key (dotted, `camera.required`), the
expected type and the value with its TOML type. Unknown keys are refused with the known ones listed.
"""

from __future__ import annotations

from typing import Any

from karnet_data.errors import ConfigError


def type_error(where: str, key: str, expected: str, value: Any) -> ConfigError:
    return ConfigError(f"{where}: {key} must be {expected}, got {value!r} ({_toml_type(value)})")


def _toml_type(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return "a list"
    return "a table" if isinstance(value, dict) else type(value).__name__


def key_path(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def no_unknown(data: dict[str, Any], known: set[str], where: str, prefix: str) -> None:
    unknown = sorted(set(data) - known)
    if unknown:
        keys = ", ".join(key_path(prefix, k) for k in unknown)
        table = f"[{prefix}]" if prefix else "the top level"
        raise ConfigError(
            f"{where}: unknown key(s) {keys}; the keys of {table} are: {', '.join(sorted(known))}"
        )


def table(data: dict[str, Any], key: str, where: str, prefix: str = "") -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise type_error(where, key_path(prefix, key), "a table", value)
    return value


def string(data: dict[str, Any], key: str, where: str, default: str, prefix: str = "") -> str:
    value = data.get(key, default)
    if not isinstance(value, str):
        raise type_error(where, key_path(prefix, key), "a string", value)
    return value


def boolean(data: dict[str, Any], key: str, where: str, default: bool, prefix: str) -> bool:
    value = data.get(key, default)
    if not isinstance(value, bool):
        raise type_error(where, key_path(prefix, key), "true or false (a boolean, unquoted)", value)
    return value


def number(data: dict[str, Any], key: str, where: str, default: float, prefix: str) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise type_error(where, key_path(prefix, key), "a number", value)
    return float(value)


def str_list(value: Any, where: str, key: str) -> tuple[str, ...]:
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise type_error(where, key, "a list of strings, e.g. ['/topic']", value)
    return tuple(value)
