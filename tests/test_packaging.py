"""colcon build of the four ament_python packages and their install layout."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

PACKAGES = ('tank_plant', 'tank_estimator', 'tank_mpc', 'tank_bringup_scripts')

ENTRY_POINTS = [
    ('tank_plant', 'plant'),
    ('tank_estimator', 'estimator'),
    ('tank_mpc', 'controller'),
    ('tank_bringup_scripts', 'simulate'),
    ('tank_bringup_scripts', 'run'),
    ('tank_bringup_scripts', 'report'),
    ('tank_bringup_scripts', 'reference_publisher'),
    ('tank_bringup_scripts', 'recorder'),
]

_LOOKUP = r'''
import json, sys
from ament_index_python.packages import get_package_prefix, get_package_share_directory
pkg = sys.argv[1]
print(json.dumps({"prefix": get_package_prefix(pkg),
                  "share": get_package_share_directory(pkg)}))
'''


def _lookup(env, pkg):
    """Resolve pkg through ament_index in a child with the sourced env."""
    proc = subprocess.run([sys.executable, '-c', _LOOKUP, pkg], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('pkg', PACKAGES)
def test_install_layout(colcon_install, pkg):
    prefix = colcon_install.install_base / pkg
    assert (prefix / 'share' / pkg / 'package.xml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / pkg).is_file()
    assert (prefix / 'share' / pkg / 'config').is_dir()
    found = _lookup(colcon_install.env, pkg)
    assert Path(found['prefix']) == prefix
    assert Path(found['share']) == prefix / 'share' / pkg


@pytest.mark.parametrize('pkg,script', ENTRY_POINTS)
def test_entry_point_installed(colcon_install, pkg, script):
    prefix = Path(_lookup(colcon_install.env, pkg)['prefix'])
    exe = prefix / 'lib' / pkg / script
    assert exe.is_file(), f'{exe} missing'
    assert os.access(exe, os.X_OK), f'{exe} not executable'
    shebang = exe.read_text().splitlines()[0]
    assert shebang.startswith('#!')
    interp = shebang[2:].strip().split()[0]
    # The shebang must be this venv's python (not the system one).
    assert Path(interp).parent == Path(sys.prefix) / 'bin', shebang
    assert os.path.realpath(interp) == os.path.realpath(sys.executable), shebang
