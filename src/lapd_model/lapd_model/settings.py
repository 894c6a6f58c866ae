"""Settings described once: a dataclass field carries its unit, range and meaning.

Every setting of the project (controller files, supervisor limits, node
parameters) is a field of a frozen dataclass declared with :func:`setting`.
The same description

* validates a YAML section (:func:`from_mapping`) and a constructed object
  (:func:`check_fields`, from ``__post_init__``), with one error message
  naming the field, its value and the allowed range;
* documents and declares the ROS parameters of the nodes
  (:func:`lapd_msgs_py.node_params.declare_settings`: the parameter
  description is :meth:`Setting.describe`, so ``ros2 param describe`` shows it).

The kind of a setting comes from its default (or ``kind`` for a required
one): ``float``, ``int``, ``bool``, ``str`` (optionally one of ``choices``),
``pair``, a 2-tuple of numbers (``ordered``: low < high), or ``strings``, a
non-empty tuple of non-empty strings (a ROS string-array parameter).  A setting whose
default is None (``kind`` given) is optional: None means "absent", e.g. "the
scenario's value"; a value given in a file is checked like any other.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import re
from collections.abc import Sequence
from dataclasses import MISSING, dataclass
from typing import Any, Mapping, TypeVar

from lapd_model.validation import ConfigError, check_keys, require_mapping

__all__ = ["Setting", "check_fields", "described_keys", "file_sections", "from_mapping", "read_section",
           "sections_named", "setting", "settings_of", "settings_table"]

KINDS = ("float", "int", "bool", "str", "pair", "strings")
T = TypeVar("T")


@dataclass(frozen=True)
class Setting:
    """What one setting means and which values it takes.

    Attributes
    ----------
    doc : str
        What it is, in a few words (no unit: see ``unit``).
    unit : str
        SI unit ('' for a pure number, a name or a switch).
    kind : {"float", "int", "bool", "str", "pair", "strings"}
    low, high : float or None
        Bounds of a number (each entry of a pair); None = unbounded.
    low_open, high_open : bool
        Whether a bound is excluded.
    choices : tuple of str
        The allowed values of a ``str`` setting (empty: any string).
    ordered : bool
        A ``pair`` must be [low, high] with low < high.
    """

    doc: str
    unit: str = ""
    kind: str = "float"
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    ordered: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind = {self.kind!r}: must be one of {', '.join(KINDS)}")

    # ------------------------------------------------------------------ text
    def allowed(self) -> str:
        """The allowed values in words, e.g. ``a number in (0, 1]``."""
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return f"one of {', '.join(self.choices)}" if self.choices else "a string"
        if self.kind == "strings":
            return "a non-empty list of non-empty strings"
        left = "(" if self.low_open or self.low is None else "["
        right = ")" if self.high_open or self.high is None else "]"
        if self.kind == "int":
            lo = "-inf" if self.low is None else f"{int(self.low)}"
            hi = "inf" if self.high is None else f"{int(self.high)}"
            return f"an integer in {left}{lo}, {hi}{right}"
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        if self.kind == "pair":
            order = ", low < high" if self.ordered else ""
            return f"a pair [a, b] of numbers in {left}{lo}, {hi}{right}{order}"
        return f"a number in {left}{lo}, {hi}{right}"

    def meaning(self) -> str:
        """``doc, unit``."""
        return f"{self.doc}, {self.unit}" if self.unit else self.doc

    def describe(self) -> str:
        """One line for a parameter description: meaning and allowed values."""
        return f"{self.meaning()}; {self.allowed()}"

    # ------------------------------------------------------------------ check
    def check(self, value: Any, label: str) -> Any:
        """``value`` converted to the setting's kind, or :class:`ConfigError` naming ``label``."""
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise self._error(label, value)
            return value
        if self.kind == "str":
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise self._error(label, value)
            return value
        if self.kind == "pair":
            return self._check_pair(value, label)
        if self.kind == "strings":
            if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) == 0 or not all(
                    isinstance(entry, str) and entry.strip() for entry in value):
                raise self._error(label, value)
            return tuple(value)
        if self.kind == "int":
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            if isinstance(value, bool) or not isinstance(value, int) or not self._in_range(value):
                raise self._error(label, value)
            return value
        return self._number(value, label)

    def _check_pair(self, value: Any, label: str) -> tuple[float, float]:
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2:
            raise self._error(label, value)
        low, high = (self._number(entry, f"{label}[{i}]") for i, entry in enumerate(value))
        if self.ordered and not low < high:
            raise ConfigError(f"{label} = {list(value)!r}: low must be below high ({self.meaning()})")
        return low, high

    def _number(self, value: Any, label: str) -> float:
        entry = dataclasses.replace(self, kind="float") if self.kind == "pair" else self
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise entry._error(label, value)
        value = float(value)
        if not (math.isfinite(value) and self._in_range(value)):
            raise entry._error(label, value)
        return value

    def _in_range(self, value: float) -> bool:
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return not (self.high is not None and (value >= self.high if self.high_open else value > self.high))

    def _error(self, label: str, value: Any) -> ConfigError:
        return ConfigError(f"{label} = {value!r}: must be {self.allowed()} ({self.meaning()})")


def setting(default: Any = MISSING, *, doc: str, unit: str = "", kind: str | None = None,
            low: float | None = None, high: float | None = None, low_open: bool = False,
            high_open: bool = False, choices: Sequence[str] = (), ordered: bool = False) -> Any:
    """A dataclass field described by a :class:`Setting` (kind taken from ``default``)."""
    if kind is None:
        if default is MISSING:
            raise ValueError("a required setting needs its kind")
        kind = _kind_of(default)
    described = Setting(doc=doc, unit=unit, kind=kind, low=low, high=high, low_open=low_open,
                        high_open=high_open, choices=tuple(choices), ordered=ordered)
    return dataclasses.field(default=default, metadata={"setting": described})


def _kind_of(default: Any) -> str:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "int"
    if isinstance(default, float):
        return "float"
    if isinstance(default, str):
        return "str"
    if isinstance(default, tuple) and len(default) == 2:
        return "pair"
    raise ValueError(f"default {default!r}: no setting kind for it")


def settings_of(cls: type) -> dict[str, tuple[Setting, Any]]:
    """``name -> (Setting, default or dataclasses.MISSING)`` of every described field of ``cls``."""
    out = {}
    for f in dataclasses.fields(cls):
        described = f.metadata.get("setting")
        if described is not None:
            out[f.name] = (described, f.default)
    return out


def check_fields(instance: Any, where: str = "") -> None:
    """Validate and convert every described field of a frozen dataclass instance in place.

    Call it first in ``__post_init__``; cross-field rules follow it there.  An optional
    setting (default None) left at None is not checked.
    """
    for name, (described, default) in settings_of(type(instance)).items():
        value = getattr(instance, name)
        if value is None and default is None:
            continue
        object.__setattr__(instance, name, described.check(value, f"{where}{name}"))


def read_section(cls: type, mapping: Mapping[str, Any] | None, where: str = "",
                 names: Sequence[str] | None = None) -> dict[str, Any]:
    """The validated values of the keys a YAML section gives (absent ones are left out).

    Parameters
    ----------
    cls : dataclass type
        Its fields described by :func:`setting`.
    mapping : mapping or None
        The section (None = empty).
    where : str
        Prefix naming the section in messages, e.g. ``"nmpc."``.
    names : sequence of str, optional
        The fields the section may hold (default: every described field of ``cls``).

    Raises
    ------
    ConfigError
        On an unknown key, or a value out of its setting's range (naming the field, its
        value and the allowed range); on a missing key of a setting without default.
    """
    section = require_mapping(mapping if mapping is not None else {}, where.rstrip(".") or "section")
    described = settings_of(cls)
    keys = list(described) if names is None else list(names)
    check_keys(section, keys, where)
    values = {}
    for name in keys:
        setting_, default = described[name]
        if name in section:
            values[name] = setting_.check(section[name], f"{where}{name}")
        elif default is MISSING:
            raise ConfigError(f"missing key {where}{name} ({setting_.meaning()})")
    return values


def from_mapping(cls: type[T], mapping: Mapping[str, Any] | None, where: str = "",
                 **given: Any) -> T:
    """Build ``cls`` from a YAML section: unknown keys refused, absent ones take their defaults.

    Parameters
    ----------
    cls : dataclass type
        Its fields described by :func:`setting`.
    mapping : mapping or None
        The section (None = empty).
    where : str
        Prefix naming the section in messages, e.g. ``"nmpc."``.
    **given
        Values of fields that do not come from the section (they are not
        accepted as keys in it).

    Raises
    ------
    ConfigError
        Naming the field, its value and the allowed range.
    """
    names = [name for name in settings_of(cls) if name not in given]
    values = {**given, **read_section(cls, mapping, where, names)}
    try:
        return cls(**values)
    except ConfigError as exc:  # a rule between fields (each one is valid by now)
        raise ConfigError(f"{where}{exc}") from None


# ---------------------------------------------------------------------- docs
#: Header of a settings table in the docs (:func:`settings_table`).
TABLE_HEADER = ("| key | unit | allowed | default | meaning |", "|---|---|---|---|---|")


def _shown(default: Any) -> str:
    if default is MISSING:
        return "required"
    if default is None:
        return "absent"
    if isinstance(default, bool):
        return str(default).lower()
    if isinstance(default, float):
        return repr(default)
    if isinstance(default, str):
        return f"`{default!r}`" if default == "" else f"`{default}`"
    if isinstance(default, tuple):
        return "[" + ", ".join(_shown(entry) for entry in default) + "]"
    return str(default)


def described_keys(sections: Sequence[tuple[type, str]]) -> dict[str, tuple[Setting, Any]]:
    """``key -> (Setting, default)`` of every setting of ``(cls, prefix)`` pairs, sections included.

    A field of ``cls`` that is no setting but a section (a nested dataclass of settings, e.g.
    ``CellConfig.ccd``) gives its settings under ``prefix + field + "."``, with the defaults of
    the section's default (the CCD's rate is not the pyrometer's).
    """
    keys: dict[str, tuple[Setting, Any]] = {}
    for cls, prefix in sections:
        _collect(cls, prefix, None, keys)
    return keys


def _collect(cls: Any, prefix: str, instance: Any, keys: dict[str, tuple[Setting, Any]]) -> None:
    if isinstance(cls, Mapping):  # a map of keys to settings (YAML keys that are no Python names)
        for name, described in cls.items():
            keys[f"{prefix}{name}"] = (described, MISSING)
        return
    for f in dataclasses.fields(cls):
        if instance is not None:
            value = getattr(instance, f.name)
        else:
            value = f.default_factory() if f.default_factory is not MISSING else f.default
        described = f.metadata.get("setting")
        if described is not None:
            keys[f"{prefix}{f.name}"] = (described, value)
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            _collect(type(value), f"{prefix}{f.name}.", value, keys)


def settings_table(sections: Sequence[tuple[type, str]]) -> list[str]:
    """The Markdown rows (header included) describing the settings of ``(cls, prefix)`` pairs.

    The docs show the settings through these tables, so that a setting is described only by
    its field (``lapd-model settings`` prints one; a test compares the docs with them).
    Sections are expanded (:func:`described_keys`).
    """
    rows = list(TABLE_HEADER)
    for key, (described, default) in described_keys(sections).items():
        allowed = described.allowed().replace("|", "\\|")
        rows.append(f"| `{key}` | {described.unit or '-'} | {allowed} | {_shown(default)} | {described.doc} |")
    return rows


def sections_named(specs: Sequence[str]) -> list[tuple[type, str]]:
    """The ``(class, prefix)`` pairs that ``MODULE.CLASS[=PREFIX]`` entries name.

    Raises
    ------
    ConfigError
        For an entry that names no dataclass of settings.
    """
    sections = []
    for spec in specs:
        dotted, _, prefix = spec.partition("=")
        module_name, _, class_name = dotted.rpartition(".")
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError, ValueError):
            raise ConfigError(f"{dotted!r}: no such class (MODULE.CLASS, e.g. lapd_model.scenario.NoiseSection)") \
                from None
        settings_map = isinstance(cls, Mapping) and bool(cls) and all(isinstance(v, Setting) for v in cls.values())
        if not (settings_map or (isinstance(cls, type) and dataclasses.is_dataclass(cls)
                                 and described_keys([(cls, "")]))):
            raise ConfigError(f"{dotted}: not a dataclass of settings (nor a map of keys to settings)")
        sections.append((cls, prefix))
    return sections


#: The comment line of a settings file (``lapd_ws/config/*.yaml``) that names the dataclasses
#: describing its keys, e.g. ``# settings: lapd_nmpc.config.NmpcConfig=nmpc. ...``; the file
#: itself does not describe them again (tests/test_settings_once.py).
FILE_SPEC = re.compile(r"^# settings: (?P<spec>.+)$", re.MULTILINE)


def file_sections(text: str, source: str = "file") -> list[tuple[type, str]]:
    """The ``(class, prefix)`` pairs the ``# settings:`` line of a settings file's ``text`` names.

    Raises
    ------
    ConfigError
        When ``text`` has no such line, or it names no dataclass of settings.
    """
    found = FILE_SPEC.search(text)
    if found is None:
        raise ConfigError(f"{source}: no '# settings: MODULE.CLASS[=PREFIX] ...' line")
    return sections_named(found["spec"].split())
