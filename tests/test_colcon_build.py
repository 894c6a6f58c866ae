"""Build the workspace with colcon, like a ROS developer would."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
TOOLS_VENV = REPO_ROOT / '.venv-tools'
TOOLS_REQS = ['colcon-common-extensions==0.3.0', 'setuptools==80.9.0']
PACKAGES = sorted(p.parent.name for p in (REPO_ROOT / 'src').glob('*/package.xml'))


def _clean_env() -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ('VIRTUAL_ENV', 'PYTHONPATH', 'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH',
                        'PYTHONHOME')}
    env['PATH'] = os.pathsep.join(
        p for p in env.get('PATH', '').split(os.pathsep) if not p.startswith(str(REPO_ROOT / '.venv')))
    env['PIP_DISABLE_PIP_VERSION_CHECK'] = '1'
    return env


@pytest.fixture(scope='session')
def colcon() -> Path:
    """colcon from a cached tool venv (.venv-tools); created on first use."""
    exe = TOOLS_VENV / 'bin' / 'colcon'
    stamp = TOOLS_VENV / '.lapd-tools-stamp'
    want = '\n'.join(TOOLS_REQS)
    if exe.exists() and stamp.exists() and stamp.read_text() == want:
        return exe
    env = _clean_env()
    base = getattr(sys, '_base_executable', sys.executable)
    subprocess.run([base, '-m', 'venv', str(TOOLS_VENV)], check=True, env=env)
    proc = subprocess.run(
        [str(TOOLS_VENV / 'bin' / 'python'), '-m', 'pip', 'install', '-q', *TOOLS_REQS],
        env=env, capture_output=True, text=True)
    assert proc.returncode == 0, f'installing {TOOLS_REQS} failed:\n{proc.stdout}\n{proc.stderr}'
    stamp.write_text(want)
    return exe


@pytest.mark.slow
def test_colcon_build(colcon, tmp_path, config_dir):
    install = tmp_path / 'install'
    # --log-base is a global colcon option: it must come before the verb.
    cmd = [str(colcon), '--log-base', str(tmp_path / 'log'), 'build', '--base-paths', '../src',
           '--build-base', str(tmp_path / 'build'), '--install-base', str(install)]
    proc = subprocess.run(cmd, cwd=REPO_ROOT / 'lapd_ws', env=_clean_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}\n{proc.stderr}'
    for name in PACKAGES:
        marker = install / name / 'share' / 'ament_index' / 'resource_index' / 'packages' / name
        assert marker.is_file(), f'{name} not installed by colcon:\n{proc.stdout}'
        assert (install / name / 'share' / name / 'package.xml').is_file()
    # lapd_model installs the shared YAML parameters (if any have been written yet).
    for yaml_file in sorted(Path(config_dir).glob('*.yaml')):
        installed = install / 'lapd_model' / 'share' / 'lapd_model' / 'config' / yaml_file.name
        assert installed.is_file(), f'{yaml_file.name} not installed into share/lapd_model/config'
