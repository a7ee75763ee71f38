"""TOML configuration with a stated source for every numeric value.

Every number in ``configs/*.toml`` is written as an inline table
``{ value = ..., source = "..." }`` whose source begins with ``paper``, ``derived`` or
``assumed``.  :func:`load_toml_with_sources` strips the sources (returning a plain
dictionary for pydantic) and returns them separately, keyed by dotted path, so that
``docs/parameters.md`` can be generated from the configuration itself.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SOURCE_KINDS = ("paper", "derived", "assumed")


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names field, value and rule."""


@dataclass(frozen=True)
class Sourced:
    """The raw configuration and the source of each numeric value."""

    data: dict[str, Any]
    sources: dict[str, str]


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _is_numeric_leaf(x: Any) -> bool:
    if _is_number(x):
        return True
    if isinstance(x, list) and x and all(_is_numeric_leaf(v) for v in x):
        return True
    return False


def _strip(node: Any, path: str, sources: dict[str, str], prefix: str = "") -> Any:
    # ``prefix`` (the file's stem) only qualifies the field in error messages, as
    # format_validation_error does, so every message names the field the same way.
    where = f"{prefix}.{path}" if prefix and path else (path or prefix)
    if isinstance(node, dict):
        if set(node) == {"value", "source"}:
            src = node["source"]
            if not isinstance(src, str) or src.split(":")[0].split(" ")[0] not in SOURCE_KINDS:
                raise ConfigError(
                    f"{where}.source must begin with one of {', '.join(SOURCE_KINDS)}; got {src!r}"
                )
            sources[path] = src
            return node["value"]
        return {
            k: _strip(v, f"{path}.{k}" if path else k, sources, prefix) for k, v in node.items()
        }
    if isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        return [_strip(v, f"{path}[{i}]", sources, prefix) for i, v in enumerate(node)]
    if _is_numeric_leaf(node):
        raise ConfigError(
            f'{where} must state its source as {{ value = ..., source = "paper|derived|assumed'
            f' ..." }}; got a bare {node!r}'
        )
    return node


def load_toml_with_sources(path: str | Path) -> Sourced:
    """Read a TOML file, check and strip the ``{value, source}`` tables.

    Raises
    ------
    ConfigError
        The file is missing, is not TOML, or has a number without a source.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {str(p)!r} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"config file {str(p)!r} cannot be read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text (TOML)") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from None
    sources: dict[str, str] = {}
    data = _strip(raw, "", sources, p.stem)
    return Sourced(data=data, sources=sources)


def format_validation_error(prefix: str, exc: Any) -> str:
    """One line naming the field, the value and the rule from a pydantic ValidationError.

    A model-level rule (a ``model_validator``) reports on the whole table; when its
    message begins with one of the table's keys, that key is folded into the field and
    its value shown, so the line still names field, value and rule.
    """
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err.get("loc", ()))
        field = f"{prefix}.{loc}" if loc else prefix
        msg = err.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        if msg.startswith("Input should be "):  # pydantic's wording, the house's rule wording
            msg = "must be " + msg[len("Input should be ") :]
        inp = err.get("input")
        if err.get("type") == "extra_forbidden":
            shown = "a table" if isinstance(inp, dict) else repr(inp)
            parts.append(f"{field} is not a known setting; got {shown}")
        elif err.get("type") == "missing":
            parts.append(f"{field} is required but missing")
        elif isinstance(inp, dict):
            key = msg.split(" ", 1)[0]
            if key in inp and not isinstance(inp[key], dict) and " " in msg:
                rest = msg.split(" ", 1)[1]
                shown = "" if "got " in rest or repr(inp[key]) in rest else f"; got {inp[key]!r}"
                parts.append(f"{field}.{key} {rest}{shown}")
            else:
                parts.append(f"{field}: {msg}")
        elif err.get("type") == "value_error" and "got " in msg:  # validator shows the value
            parts.append(f"{field} {msg}")
        else:
            parts.append(f"{field} {msg}; got {inp!r}")
    more = len(exc.errors()) - 3
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)
