"""Schema-driven validation of configuration mappings.

Every configuration file of the project (model parameters, controller
settings, scenarios) is a YAML mapping of sections.  This module checks one
section against a declared list of fields and raises :class:`ConfigError`
with a message that names the offending field, its value and the allowed
range, so that a bad file is refused at start with one readable line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class Number:
    """A real-valued field and its allowed range.

    Parameters
    ----------
    name : str
        Key in the YAML section.
    low, high : float or None
        Bounds; ``None`` means unbounded on that side.
    low_open, high_open : bool
        Whether the bound itself is excluded.
    doc : str
        What the field means, with its unit; used in error messages.
    default : float or None
        Value used when the key is absent; ``None`` makes the key required.
    """

    name: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    doc: str = ""
    default: float | None = None

    def allowed(self) -> str:
        """Human-readable allowed range, e.g. ``(0, 1]``."""
        left = "(" if self.low_open or self.low is None else "["
        right = ")" if self.high_open or self.high is None else "]"
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        return f"{left}{lo}, {hi}{right}"

    def check(self, value: Any, where: str) -> float:
        """Return ``value`` as a float or raise :class:`ConfigError`."""
        label = f"{where}{self.name}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(
                f"{label} = {value!r}: must be a number in {self.allowed()}"
                + (f" ({self.doc})" if self.doc else "")
            )
        value = float(value)
        bad = not math.isfinite(value)
        if self.low is not None:
            bad |= value <= self.low if self.low_open else value < self.low
        if self.high is not None:
            bad |= value >= self.high if self.high_open else value > self.high
        if bad:
            raise ConfigError(
                f"{label} = {value!r}: must be in {self.allowed()}"
                + (f" ({self.doc})" if self.doc else "")
            )
        return value


def positive(name: str, doc: str = "", default: float | None = None) -> Number:
    """A strictly positive field."""
    return Number(name, low=0.0, low_open=True, doc=doc, default=default)


def fraction(name: str, doc: str = "", default: float | None = None) -> Number:
    """A field in (0, 1]."""
    return Number(name, low=0.0, high=1.0, low_open=True, doc=doc, default=default)


def check_keys(section: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Refuse keys that are not in ``allowed``, naming them."""
    allowed = list(allowed)
    unknown = sorted(set(section) - set(allowed))
    if unknown:
        raise ConfigError(
            f"unknown key {where}{unknown[0]!r} (allowed: {', '.join(allowed)})"
        )


def require_mapping(value: Any, where: str) -> Mapping[str, Any]:
    """Return ``value`` if it is a mapping, else raise naming ``where``."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where or 'file'}: must be a mapping, got {type(value).__name__}")
    return value


def read_numbers(section: Any, fields: Iterable[Number], where: str) -> dict[str, float]:
    """Validate a section of numeric fields.

    Parameters
    ----------
    section : mapping
        The YAML section.
    fields : iterable of Number
        Its declared fields.
    where : str
        Prefix naming the section in messages, e.g. ``"identified."``.

    Returns
    -------
    dict
        Field name to validated float.
    """
    fields = list(fields)
    section = require_mapping(section, where.rstrip("."))
    check_keys(section, [f.name for f in fields], where)
    values = {}
    for field in fields:
        if field.name not in section:
            if field.default is None:
                raise ConfigError(f"missing key {where}{field.name} ({field.doc or 'required'})")
            values[field.name] = field.default
        else:
            values[field.name] = field.check(section[field.name], where)
    return values


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key given twice in one mapping.

    PyYAML keeps the last of two equal keys without a word, so a limit written twice in a
    file (an edit that added a line instead of changing one) would silently take the other
    value.
    """

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self.flatten_mapping(node)
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node.start_mark.line + 1)
                except TypeError:
                    continue  # an unhashable key: the constructor below reports it
                if first != key_node.start_mark.line + 1:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicated key {key!r} (first at line {first})", key_node.start_mark)
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file, turning I/O and syntax errors into :class:`ConfigError`.

    Every lapd YAML file (model parameters, controller settings, cell, scenario, experiment)
    is read through here; a key given twice in one mapping is refused, naming it and both lines.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: malformed YAML{at}: {getattr(exc, 'problem', exc)}") from exc
