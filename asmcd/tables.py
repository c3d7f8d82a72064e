"""Strict reading of TOML tables: every value checked, every error names its key.

Used by the daemon configuration and by anything else read from TOML. A
:class:`Table` wraps one mapping with its dotted path; each getter validates one
key, and :meth:`Table.finish` rejects any key nobody asked for, so a typo in a
configuration file is an error, not a silently ignored setting.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

from asmcd.errors import ConfigError

_T = TypeVar("_T")
_MISSING: Any = object()


def load_toml(path: str | Path, key: str = "") -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is a ConfigError."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError as err:
        raise ConfigError(key, f"file not found: {path}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(key, f"{path}: invalid TOML: {err}") from err
    except OSError as err:
        raise ConfigError(key, f"cannot read {path}: {err.strerror}") from err


class Table:
    """One TOML table under validation; ``path`` prefixes every key in errors."""

    def __init__(self, data: Any, path: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path, f"must be a table, got {type(data).__name__}")
        self.data: Mapping[str, Any] = data
        self.path = path
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def _get(self, name: str, default: Any) -> Any:
        self._used.add(name)
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise ConfigError(self.key(name), "is required")
        return default

    def number(self, name: str, default: float = _MISSING, *, min: float | None = None,
              max: float | None = None, strict_min: bool = False) -> float:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(self.key(name), f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(self.key(name), f"must be finite, got {value!r}")
        if min is not None and (value <= min if strict_min else value < min):
            raise ConfigError(self.key(name), f"must be {'>' if strict_min else '>='} {min:g}, "
                                              f"got {value:g}")
        if max is not None and value > max:
            raise ConfigError(self.key(name), f"must be <= {max:g}, got {value:g}")
        return value

    def positive(self, name: str, default: float = _MISSING, *, max: float | None = None) -> float:
        return self.number(name, default, min=0.0, strict_min=True, max=max)

    def integer(self, name: str, default: int = _MISSING, *, min: int | None = None,
            max: int | None = None) -> int:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(name), f"must be an integer, got {value!r}")
        if min is not None and value < min:
            raise ConfigError(self.key(name), f"must be >= {min}, got {value}")
        if max is not None and value > max:
            raise ConfigError(self.key(name), f"must be <= {max}, got {value}")
        return value

    def flag(self, name: str, default: bool = _MISSING) -> bool:
        value = self._get(name, default)
        if not isinstance(value, bool):
            raise ConfigError(self.key(name), f"must be true or false, got {value!r}")
        return value

    def text(self, name: str, default: str = _MISSING, *,
            choices: tuple[str, ...] | None = None) -> str:
        value = self._get(name, default)
        if not isinstance(value, str):
            raise ConfigError(self.key(name), f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(self.key(name), f"must be one of {list(choices)}, got {value!r}")
        return value

    def optional_text(self, name: str) -> str | None:
        if name in self.data:
            return self.text(name)
        self._used.add(name)
        return None

    def integers(self, name: str, default: list[int] = _MISSING) -> list[int]:
        value = self._get(name, default)
        if not isinstance(value, list) or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ConfigError(self.key(name), f"must be a list of integers, got {value!r}")
        return list(value)

    def table(self, name: str, *, required: bool = False) -> Table:
        value = self._get(name, _MISSING if required else {})
        return Table(value, self.key(name))

    def tables(self, name: str) -> Iterator[Table]:
        """An array of tables (``[[moves]]``), each with its index in the path."""
        value = self._get(name, [])
        if not isinstance(value, list):
            raise ConfigError(self.key(name), "must be an array of tables")
        for index, item in enumerate(value):
            yield Table(item, f"{self.key(name)}[{index}]")

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        return self._get(name, default)

    def rest(self) -> dict[str, Any]:
        """The keys nobody asked for, marking them used (for pass-through tables)."""
        extra = {k: v for k, v in self.data.items() if k not in self._used}
        self._used.update(extra)
        return extra

    def finish(self) -> None:
        """Reject keys that no getter consumed."""
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            raise ConfigError(self.key(unknown[0]),
                              "unknown key" + (f" (also unknown: {unknown[1:]})"
                                               if len(unknown) > 1 else ""))
