"""Reading and checking configuration files: the error type, the key and mapping checks, YAML.

Every configuration file of the project (model parameters, controller
settings, cell, scenarios, builds, experiments) is a YAML mapping of sections,
each described by the settings of a dataclass (:mod:`lapd_model.settings`: a
field's unit, range and meaning).  A bad file raises :class:`ConfigError` with
one readable line that names the offending field, its value and the allowed
range, so that it is refused at start.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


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


def existing_file(label: str, value: Any, base_dir: str | Path | None) -> Path:
    """The file ``value`` names, relative to ``base_dir`` (the folder of the file that names it)
    unless absolute; ConfigError naming ``label`` if it is no file name or does not exist."""
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{label} = {value!r}: must be a file name (relative to the scenario file)")
    path = Path(value)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.is_file():
        raise ConfigError(f"{label} = {value!r}: file not found ({path})")
    return path
