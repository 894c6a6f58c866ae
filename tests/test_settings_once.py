"""Every setting is described once (issue 11): the rule, checked over the source tree.

A setting is a dataclass field declared with :func:`lapd_model.settings.setting`; its
unit, range and meaning validate the YAML files and declare the ROS parameters.  These
tests read every module of ``src`` and refuse the other ways a setting used to be
described: a ``declare_parameter`` call of a node's own, a ``ParameterDescriptor`` written
by hand, a module-level table of defaults, docs or number ranges, a dataclass docstring that
describes its settings again.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import re
from pathlib import Path

import pytest

from lapd_model.parameters import SECTIONS, ModelParameters
from lapd_model.settings import (
    TABLE_HEADER,
    Setting,
    check_fields,
    described_keys,
    file_sections,
    from_mapping,
    read_section,
    sections_named,
    setting,
    settings_of,
    settings_table,
)
from lapd_model.validation import ConfigError

SRC = Path(__file__).resolve().parent.parent / "src"
#: The one module that talks to rclpy's parameter API (lapd_msgs_py.node_params.declare_settings).
DECLARING_MODULE = "lapd_msgs_py/lapd_msgs_py/node_params.py"
#: Names of the tables that described settings beside their dataclass (_DEFAULTS, _DOCS, ...).
TABLE_NAME = re.compile(r"^_?[A-Z0-9_]*(DEFAULTS|DOCS|NUMBERS|PAIRS|FIELDS|PARAMETERS)$")
#: A table of defaults or docs is refused whatever it holds; one of the others (_NUMBERS, _FIELDS,
#: ...) when it holds calls, e.g. ``positive("tau_H_s", ...)`` (a tuple of message field names is none).
ALWAYS_A_TABLE = re.compile(r"(DEFAULTS|DOCS)$")


def _modules() -> list[Path]:
    return sorted(p for p in SRC.glob("*/*/*.py") if "__pycache__" not in p.parts)


def _relative(path: Path) -> str:
    return path.relative_to(SRC).as_posix()


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _declares_by_hand(path: Path) -> list[int]:
    """Lines of ``<anything>.declare_parameter(...)`` calls and ``ParameterDescriptor`` uses."""
    lines = []
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                node.func.attr in ("declare_parameter", "declare_parameters"):
            lines.append(node.lineno)
        elif isinstance(node, ast.Name) and node.id == "ParameterDescriptor":
            lines.append(node.lineno)
    return lines


def test_no_node_declares_a_parameter_by_hand():
    """Every ROS parameter of every node is declared by declare_settings from a settings dataclass."""
    offenders = {}
    for path in _modules():
        name = _relative(path)
        if name == DECLARING_MODULE:
            continue
        lines = _declares_by_hand(path)
        if lines:
            offenders[name] = lines
    assert not offenders, f"parameters declared outside lapd_msgs_py.node_params.declare_settings: {offenders}"


def _module(path: Path):
    return importlib.import_module(".".join(path.relative_to(SRC).with_suffix("").parts[1:]))


def _resolve(expression: ast.expr, module):
    """The object a callee expression (``Name`` or ``a.b.Name``) names in ``module``."""
    if isinstance(expression, ast.Attribute):
        return getattr(_resolve(expression.value, module), expression.attr)
    assert isinstance(expression, ast.Name), ast.unparse(expression)
    return getattr(module, expression.id)


def _is_record(callee) -> bool:
    """A dataclass that is no description of a value (no doc or bounds of its own), e.g. a benchmark case."""
    if not (isinstance(callee, type) and dataclasses.is_dataclass(callee)):
        return False
    return not {f.name for f in dataclasses.fields(callee)} & {"doc", "low", "high", "default"}


def test_no_module_keeps_a_table_of_defaults_or_docs():
    """A module-level table of defaults, docs or number ranges (_DEFAULTS, _DOCS, _NUMBERS, a tuple of
    ``positive("tau_H_s", ...)``) describes settings beside their dataclass; a table of calls holds
    :class:`~lapd_model.settings.Setting` entries (a list entry, a key that is no Python name) or records."""
    pytest.importorskip("rclpy")
    offenders = []
    for path in _modules():
        for node in _tree(path).body:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] \
                if isinstance(node, ast.AnnAssign) else []
            value = getattr(node, "value", None)
            if not isinstance(value, (ast.Dict, ast.Tuple, ast.List, ast.Set)):
                continue
            entries = value.values if isinstance(value, ast.Dict) else value.elts
            calls = [entry for entry in entries if isinstance(entry, ast.Call)]
            for target in targets:
                if not isinstance(target, ast.Name):
                    continue
                named = TABLE_NAME.match(target.id)
                if named and (ALWAYS_A_TABLE.search(target.id) or calls):
                    offenders.append(f"{_relative(path)}:{node.lineno} {target.id}")
                    continue
                module = _module(path) if calls else None
                for call in calls:
                    callee = _resolve(call.func, module)
                    if callee is not Setting and not _is_record(callee):
                        offenders.append(f"{_relative(path)}:{node.lineno} {target.id}: {ast.unparse(call.func)}")
                        break
    assert not offenders, offenders


def _settings_dataclasses() -> list[type]:
    """Every dataclass of ``src`` with at least one described field (importing every module)."""
    pytest.importorskip("rclpy")
    found: dict[str, type] = {}
    for path in _modules():
        if path.name == "__init__.py":
            continue
        for value in vars(_module(path)).values():
            if isinstance(value, type) and dataclasses.is_dataclass(value) and settings_of(value):
                found[f"{value.__module__}.{value.__qualname__}"] = value
    return [found[name] for name in sorted(found)]


def test_every_field_of_a_settings_dataclass_is_described():
    """A field is a setting, or a section: a nested dataclass whose own fields are settings."""
    classes = _settings_dataclasses()
    assert len(classes) >= 20, [c.__name__ for c in classes]
    for cls in classes:
        described = settings_of(cls)
        for f in dataclasses.fields(cls):
            if f.name in described:
                setting_ = described[f.name][0]
                assert isinstance(setting_, Setting) and setting_.doc == setting_.doc.strip() != "", (cls, f.name)
                continue
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            assert dataclasses.is_dataclass(default) and settings_of(type(default)), \
                f"{cls.__module__}.{cls.__qualname__}.{f.name}: neither a setting nor a section of settings"


def test_no_docstring_describes_a_setting_again():
    """The field's setting is its description: no numpydoc entry for it in the class docstring."""
    offenders = []
    for cls in _settings_dataclasses():
        doc = cls.__doc__ or ""
        for name in settings_of(cls):
            entry = rf"^\s*(\w+\s*,\s*)*{re.escape(name)}(\s*,\s*\w+)*\s*:"
            if re.search(entry, doc, re.MULTILINE):
                offenders.append(f"{cls.__module__}.{cls.__qualname__}.{name}")
    assert not offenders, offenders


def test_the_parameter_file_sections_hold_every_model_parameter_once():
    names = [name for section in SECTIONS.values() for name in section]
    assert sorted(names) == sorted(f.name for f in dataclasses.fields(ModelParameters))
    assert len(names) == len(set(names))


DOCS = SRC.parent / "docs"
BLOCK = re.compile(r"<!-- settings: (?P<spec>[^>]*?) -->\n(?P<table>.*?)<!-- end settings -->", re.DOTALL)


def test_the_docs_show_the_settings_as_their_fields_describe_them():
    """A settings table of the docs is the rendering of the settings (``lapd-model settings``)."""
    blocks = [(path.name, m) for path in sorted(DOCS.glob("*.md")) for m in BLOCK.finditer(path.read_text())]
    assert blocks, "no settings table in docs/"
    for name, match in blocks:
        expected = "\n".join(settings_table(sections_named(match["spec"].split()))) + "\n"
        assert match["table"] == expected, f"docs/{name}: regenerate with lapd-model settings {match['spec']}"


def test_lapd_model_settings_prints_the_table(capsys):
    from lapd_model.cli import main

    assert main(["settings", "lapd_model.scenario.NoiseSection=plant.noise."]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[:2] == list(TABLE_HEADER)
    assert rows[2] == ("| `plant.noise.height_mm` | mm | a number in [0, inf) | 0.0 "
                       "| std dev of the height measurement noise |")
    assert main(["settings", "lapd_model.scenario.Nothing"]) == 2


#: Prose of the docs that names a setting's default: "`compile` (default true", "`rescue_solver`,
#: default `ipopt`", "`lockstep_max_dt_s`. Its default 0".
DEFAULT_IN_PROSE = re.compile(r"`(?P<key>\w+)`[^`|\n]{0,12}?\bdefault:? `?(?P<value>[-+\w.]+)")
WORD_VALUES = {"true": True, "on": True, "false": False, "off": False}


def _same_default(text: str, default) -> bool:
    if isinstance(default, bool):
        return WORD_VALUES.get(text.lower()) is default
    if isinstance(default, (int, float)):
        try:
            return float(text) == float(default)
        except ValueError:
            return False
    return text == str(default)


def test_the_docs_prose_gives_each_setting_its_own_default():
    """Where the docs' prose names a setting's default, it is the field's (a default written twice
    must not drift); a name that several settings share must match one of them."""
    defaults: dict[str, list] = {}
    for cls in _settings_dataclasses():
        for name, (_, default) in settings_of(cls).items():
            defaults.setdefault(name, []).append(default)
    checked, drifted = 0, []
    for path in sorted(DOCS.glob("*.md")) + [SRC.parent / "README.md"]:
        for match in DEFAULT_IN_PROSE.finditer(path.read_text()):
            if match["key"] not in defaults:
                continue
            checked += 1
            if not any(_same_default(match["value"], default) for default in defaults[match["key"]]):
                drifted.append(f"{path.name}: `{match['key']}` default {match['value']} "
                               f"(the setting's: {defaults[match['key']]})")
    assert checked >= 5
    assert not drifted, drifted


CONFIG = SRC.parent / "lapd_ws" / "config"
#: The settings files: every key of them is a setting (scenario and build files hold profiles too,
#: docs/scenarios.md and docs/builds.md describe those).
SETTINGS_FILES = ("cell.yaml", "controller.yaml", "controller_realtime.yaml", "model_params.yaml")
KEY_LINE = re.compile(r"^(?P<indent> *)(?P<key>[A-Za-z_]\w*):(?P<value>.*)$")


def _keys(text: str) -> list[tuple[int, str, str]]:
    """``(line number, dotted key, text after the colon)`` of every key line of a block-style YAML text."""
    keys, parents = [], []  # parents: (indent, key) of the enclosing sections
    for number, line in enumerate(text.splitlines(), start=1):
        match = KEY_LINE.match(line)
        if match is None:
            continue
        indent = len(match["indent"])
        while parents and parents[-1][0] >= indent:
            parents.pop()
        keys.append((number, ".".join([key for _, key in parents] + [match["key"]]), match["value"]))
        if not match["value"].strip():
            parents.append((indent, match["key"]))
    return keys


def _words(text: str) -> str:
    return " ".join(re.sub(r"[^\w]+", " ", text.lower()).split())


def test_no_shipped_yaml_file_describes_a_key_beside_it():
    """A key's meaning, unit and range are its setting's (``lapd-model settings FILE``); a comment on
    a line of its own says why a value was chosen, never a comment after the value."""
    files = sorted(CONFIG.rglob("*.yaml"))
    assert len(files) >= 8
    offenders = [f"{path.relative_to(CONFIG)}:{number} {key}" for path in files
                 for number, key, value in _keys(path.read_text()) if re.search(r"\s#", value)]
    assert not offenders, f"comments after a value (move a why-note onto its own line above the key): {offenders}"


@pytest.mark.parametrize("name", SETTINGS_FILES)
def test_a_settings_file_names_the_settings_of_its_keys_and_repeats_none(name):
    """The ``# settings:`` line of the file names the dataclasses whose fields are its keys (so
    ``lapd-model settings FILE`` documents each one), and no comment repeats a setting's doc."""
    text = (CONFIG / name).read_text()
    sections = file_sections(text, name)
    described = {key: setting_ for key, (setting_, _) in described_keys(sections).items()}
    # model_params.yaml groups the flat fields of ModelParameters in sections (lapd_model.parameters.SECTIONS)
    unprefixed = {key for key in described if "." not in key}
    leaves = [(number, key) for number, key, value in _keys(text) if value.strip()]
    assert leaves
    undescribed = [f"{name}:{number} {key}" for number, key in leaves
                   if key not in described and key.rpartition(".")[2] not in unprefixed]
    assert not undescribed, f"keys the '# settings:' line does not describe: {undescribed}"
    comments = _words(" ".join(line.lstrip()[1:] for line in text.splitlines() if line.lstrip().startswith("#")))
    repeated = [key for key, setting_ in described.items()
                if len(setting_.doc.split()) >= 3 and _words(setting_.doc) in comments]
    assert not repeated, f"{name}: comments repeat the description of {repeated}"


def test_lapd_model_settings_documents_a_settings_file(capsys):
    from lapd_model.cli import main

    assert main(["settings", str(CONFIG / "cell.yaml")]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert rows[:2] == list(TABLE_HEADER)
    assert "| `pyrometer.rate_hz` | Hz | a number in (0, inf) | 200.0 | sample rate |" in rows
    assert "| `ccd.rate_hz` | Hz | a number in (0, inf) | 100.0 | sample rate |" in rows  # the section's default
    assert any(row.startswith("| `part_heat.absorptivity` |") for row in rows)
    assert main(["settings", str(CONFIG / "scenarios" / "drift.yaml")]) == 2
    assert "no '# settings: MODULE.CLASS[=PREFIX] ...' line" in capsys.readouterr().err


# --------------------------------------------------------------------------- the kinds the nodes and files need
@dataclasses.dataclass(frozen=True)
class _Listed:
    topics: tuple[str, ...] = setting(("/a", "/b"), kind="strings", doc="topics")
    seed: int | None = setting(None, kind="int", doc="seed, the scenario's if absent", low=0)

    def __post_init__(self):
        check_fields(self)


def test_a_string_list_and_an_optional_setting():
    assert _Listed() == _Listed(("/a", "/b"), None)
    assert from_mapping(_Listed, {"topics": ["/c"], "seed": 3}) == _Listed(("/c",), 3)
    for topics in ([], [""], "/c", [5]):
        with pytest.raises(ConfigError, match=r"x\.topics = .*: must be a non-empty list of non-empty strings"):
            from_mapping(_Listed, {"topics": topics}, "x.")
    with pytest.raises(ConfigError, match=r"x\.seed = -1: must be an integer in \[0, inf\) \(seed, the scenario's"):
        from_mapping(_Listed, {"seed": -1}, "x.")
    with pytest.raises(ConfigError, match=r"seed = 1\.5: must be an integer"):
        _Listed(seed=1.5)


def test_read_section_gives_only_the_keys_present():
    assert read_section(_Listed, {"seed": 2}, "x.") == {"seed": 2}
    assert read_section(_Listed, None) == {}
    with pytest.raises(ConfigError, match=r"unknown key x\.'topics' \(allowed: seed\)"):
        read_section(_Listed, {"topics": ["/c"]}, "x.", names=("seed",))
