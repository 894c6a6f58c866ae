"""Static checks of the ament_python package skeletons under src/."""
import ast
import re
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
PACKAGES = sorted(p.parent.name for p in (REPO_ROOT / 'src').glob('*/package.xml'))
EXPECTED = {'lapd_model', 'lapd_msgs_py', 'lapd_plant', 'lapd_nmpc', 'lapd_ancillary', 'lapd_sim', 'lapd_supervisor',
            'lapd_bag', 'lapd_identification', 'lapd_foxglove'}
SCRIPT_RE = re.compile(r'^\s*([A-Za-z0-9_.\-]+)\s*=\s*[A-Za-z0-9_.]+\s*:\s*[A-Za-z0-9_.]+\s*$')


def console_scripts(setup_py: Path) -> list[str]:
    """Names of the console_scripts declared in a setup.py (parsed, not executed)."""
    tree = ast.parse(setup_py.read_text())
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == 'console_scripts':
                    for elt in getattr(value, 'elts', []):
                        match = SCRIPT_RE.match(elt.value) if isinstance(elt, ast.Constant) else None
                        assert match, f'{setup_py}: malformed console script {ast.dump(elt)}'
                        names.append(match.group(1))
    return names


def test_expected_packages_present():
    assert EXPECTED <= set(PACKAGES), f'missing packages: {EXPECTED - set(PACKAGES)}'


@pytest.mark.parametrize('name', PACKAGES)
def test_package_xml(name):
    root = ET.parse(REPO_ROOT / 'src' / name / 'package.xml').getroot()
    assert root.tag == 'package'
    assert root.get('format') == '3'
    assert root.findtext('name') == name
    maintainers = root.findall('maintainer')
    assert maintainers and all('@' in (m.get('email') or '') for m in maintainers)
    assert root.findtext('license')
    assert root.findtext('export/build_type') == 'ament_python'
    assert 'python3-pytest' in [e.text for e in root.findall('test_depend')]


@pytest.mark.parametrize('name', PACKAGES)
def test_package_layout(name):
    pkg = REPO_ROOT / 'src' / name
    assert (pkg / 'resource' / name).is_file()
    assert (pkg / name / '__init__.py').is_file()
    assert (pkg / 'setup.cfg').is_file()
    cfg = (pkg / 'setup.cfg').read_text()
    assert f'$base/lib/{name}' in cfg
    assert re.search(rf"""package_name\s*=\s*['"]{name}['"]|name\s*=\s*['"]{name}['"]""",
                     (pkg / 'setup.py').read_text())


@pytest.mark.parametrize('name', PACKAGES)
def test_console_scripts_on_path(name):
    for script in console_scripts(REPO_ROOT / 'src' / name / 'setup.py'):
        assert shutil.which(script), f'{script} (from {name}) is not on PATH; run scripts/setup.sh'


def imported_lapd_packages(name: str) -> set[str]:
    """The other lapd packages that the code of package ``name`` imports (anywhere in a module)."""
    found = set()
    for path in (REPO_ROOT / 'src' / name / name).rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            found.update(m.split('.')[0] for m in modules if m.split('.')[0] in PACKAGES)
    return found - {name}


@pytest.mark.parametrize('name', PACKAGES)
def test_package_xml_lists_the_lapd_packages_it_imports(name):
    """colcon and rosdep see only package.xml: every lapd package the code imports is a dependency."""
    root = ET.parse(REPO_ROOT / 'src' / name / 'package.xml').getroot()
    declared = {e.text for tag in ('depend', 'exec_depend', 'build_depend') for e in root.findall(tag)}
    missing = imported_lapd_packages(name) - declared
    assert not missing, f'src/{name}/package.xml does not list {sorted(missing)}, which its code imports'
