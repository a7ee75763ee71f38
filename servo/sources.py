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


def _strip(node: Any, path: str, sources: dict[str, str]) -> Any:
    if isinstance(node, dict):
        if set(node) == {"value", "source"}:
            src = node["source"]
            if not isinstance(src, str) or not src.split(":")[0].split(" ")[0] in SOURCE_KINDS:
                raise ConfigError(
                    f"{path}.source must begin with one of {', '.join(SOURCE_KINDS)}; "
                    f"got {src!r}"
                )
            sources[path] = src
            return node["value"]
        return {k: _strip(v, f"{path}.{k}" if path else k, sources) for k, v in node.items()}
    if isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        return [_strip(v, f"{path}[{i}]", sources) for i, v in enumerate(node)]
    if _is_numeric_leaf(node):
        raise ConfigError(
            f"{path} must state its source as {{ value = ..., source = \"paper|derived|assumed"
            f" ...\" }}; got a bare {node!r}"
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
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from None
    sources: dict[str, str] = {}
    data = _strip(raw, "", sources)
    return Sourced(data=data, sources=sources)


def format_validation_error(prefix: str, exc: Any) -> str:
    """One line naming the field, the value and the rule from a pydantic ValidationError."""
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err.get("loc", ()))
        field = f"{prefix}.{loc}" if loc else prefix
        msg = err.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        if err.get("type") == "extra_forbidden":
            parts.append(f"{field} is not a known setting")
        elif err.get("type") == "missing":
            parts.append(f"{field} is required but missing")
        else:
            inp = err.get("input")
            shown = repr(inp) if not isinstance(inp, dict) else "a table"
            parts.append(f"{field} {msg}; got {shown}")
    more = len(exc.errors()) - 3
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)
