"""The repository is a ROS 2 package: `colcon build --packages-select laser_ros` (package.xml,
build type ament_python, through setup.py / setup.cfg / pyproject.toml) installs what
`ros2 run laser_ros <executable>` and `ros2 launch laser_ros laser_rollout.launch.py` need.

Built once per module from a copy of the repository (nothing is written into the checkout) into
a temporary build/install/log base, with the colcon of the test extra (colcon-core, colcon-ros,
colcon-package-selection); skipped where colcon is not installed. About 10 s here.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = 'laser_ros'
NODES = ('laser_policy_node', 'sim_bridge_node', 'mcap_recorder')
LAUNCH = 'laser_rollout.launch.py'
# never copied: VCS, virtual environments and caches (hidden), training output, data, bags, and
# the build/install/log folders of a colcon build at the repository root
_SKIP_TOP = {'runs', 'data', 'bags', 'build', 'install', 'log', 'figures'}

_COLCON_MODULES = ('colcon_core', 'colcon_ros', 'colcon_package_selection', 'catkin_pkg')


def _missing_colcon() -> list[str]:
    return [m for m in _COLCON_MODULES if importlib.util.find_spec(m) is None]


pytestmark = [
    pytest.mark.skipif(
        bool(_missing_colcon()),
        reason=f"colcon is not installed ({', '.join(_missing_colcon())} missing): "
        "pip install -e '.[test]' brings colcon-core, colcon-ros, colcon-package-selection",
    ),
    pytest.mark.build,
]


def _copy_source(dst: Path) -> None:
    def ignore(directory: str, names: list[str]) -> set[str]:
        out = {n for n in names if n in ('__pycache__', '.pytest_cache') or n.endswith('.egg-info')}
        if Path(directory) == REPO:
            out |= {n for n in names if n.startswith('.') or n in _SKIP_TOP}
        return out

    shutil.copytree(REPO, dst, ignore=ignore, symlinks=True)


def _sourced(
    prefix_root: Path, argv: list[str], env: dict[str, str], **kw
) -> subprocess.CompletedProcess:
    """argv run after `. <install>/setup.sh` (what `source install/setup.bash` does in bash)."""
    return subprocess.run(
        ['sh', '-c', '. "$0/setup.sh" && exec "$@"', str(prefix_root), *argv],
        env=env,
        capture_output=True,
        text=True,
        **kw,
    )


def _colcon_build(base: Path, *options: str) -> dict:
    """`colcon build --packages-select laser_ros` of the source copy in base/src, into
    base/<out>/{build,install,log}, with the interpreter running the tests."""
    out = base / ('symlink' if '--symlink-install' in options else 'plain')
    env = dict(os.environ, COLCON_HOME=str(base / 'colcon_home'), PYTHONDONTWRITEBYTECODE='1')
    for k in ('COLCON_DEFAULTS_FILE', 'COLCON_PREFIX_PATH', 'AMENT_PREFIX_PATH', 'COLCON_LOG_PATH'):
        env.pop(k, None)
    cmd = [
        sys.executable,
        '-m',
        'colcon',
        '--log-base',
        str(out / 'log'),
        'build',
        '--base-paths',
        str(base / 'src'),
        '--build-base',
        str(out / 'build'),
        '--install-base',
        str(out / 'install'),
        '--packages-select',
        PKG,
        '--event-handlers',
        'console_direct+',
        *options,
    ]
    r = subprocess.run(cmd, cwd=base, env=env, capture_output=True, text=True, timeout=300)
    return {
        'src': base / 'src' / PKG,
        'install': out / 'install',
        'prefix': out / 'install' / PKG,
        'result': r,
        'output': r.stdout + r.stderr,
        'env': env,
    }


@pytest.fixture(scope='module')
def colcon_base(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp('colcon')
    _copy_source(base / 'src' / PKG)
    return base


@pytest.fixture(scope='module')
def build(colcon_base) -> dict:
    return _colcon_build(colcon_base)


def _built(build: dict) -> Path:
    assert build['result'].returncode == 0, build['output'][-6000:]
    return build['prefix']


def test_colcon_build_succeeds_without_fallbacks(build):
    _built(build)
    out = build['output']
    # colcon-ros installs the marker and the manifest itself when a package does not (a
    # deprecated fallback, with these warnings): this package installs both explicitly
    assert "doesn't explicitly install" not in out, out[-4000:]
    assert 'Finished <<< laser_ros' in out, out[-4000:]
    # everything went to the build and install bases: nothing new in the source tree
    src = build['src']
    assert not list(src.glob('*.egg-info')) and not (src / 'build').exists()


def test_ament_index_marker_and_manifest_are_installed(build):
    prefix = _built(build)
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG
    assert marker.is_file()
    manifest = prefix / 'share' / PKG / 'package.xml'
    assert manifest.read_bytes() == (REPO / 'package.xml').read_bytes()

    from catkin_pkg.package import parse_package

    pkg = parse_package(str(manifest))
    assert pkg.name == PKG and int(pkg.package_format) == 3
    assert [e.content for e in pkg.exports if e.tagname == 'build_type'] == ['ament_python']
    project = tomllib.loads((REPO / 'pyproject.toml').read_text())['project']
    assert pkg.version == project['version'], 'package.xml <version> must follow pyproject.toml'
    run_deps = {d.name for d in pkg.exec_depends}
    assert {
        'rclpy',
        'std_msgs',
        'sensor_msgs',
        'trajectory_msgs',
        'diagnostic_msgs',
        'geometry_msgs',
        'rosgraph_msgs',
        'builtin_interfaces',
        'rcl_interfaces',
    } <= run_deps


def test_every_console_script_is_an_executable_in_lib_laser_ros(build):
    prefix = _built(build)
    libexec = prefix / 'lib' / PKG
    scripts = tomllib.loads((REPO / 'pyproject.toml').read_text())['project']['scripts']
    assert set(NODES) <= set(scripts)
    for name in scripts:
        exe = libexec / name
        assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} missing or not executable'
    # `ros2 run` looks only in lib/<package>/; nothing lands in bin/
    assert not (prefix / 'bin').exists()
    # the executables run the interpreter colcon ran with (the one that has the dependencies)
    first = (libexec / 'laser_policy_node').read_text().splitlines()[0]
    assert first.startswith('#!') and sys.executable in first, first


def test_ros2_run_lookup_through_the_ament_index(build, monkeypatch):
    """What `ros2 run laser_ros laser_policy_node` does (ros2run.api.get_executable_path):
    the package prefix from the ament index on AMENT_PREFIX_PATH, then lib/<package>/<exe>."""
    prefix = _built(build)
    if importlib.util.find_spec('ament_index_python') is None:
        pytest.skip('ament_index_python not installed (extra `ros`)')
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert Path(get_package_prefix(PKG)) == prefix
    share = Path(get_package_share_directory(PKG))
    assert (share / 'launch' / LAUNCH).is_file()  # what `ros2 launch laser_ros <file>` resolves
    for exe in NODES:
        assert os.access(Path(get_package_prefix(PKG)) / 'lib' / PKG / exe, os.X_OK)


# slow: a second colcon build; the first is test_colcon_build_succeeds_without_fallbacks
@pytest.mark.slow
def test_setup_sh_puts_the_install_tree_first_and_the_node_runs_from_it(build, tmp_path):
    """After `. install/setup.sh` the Python packages come from the install tree (not the
    checkout), and the installed laser_policy_node starts: on a missing checkpoint it stops
    with its one-line error and exit status 1, before anything is published."""
    prefix = _built(build)
    env = dict(build['env'])
    r = _sourced(
        build['install'],
        [
            sys.executable,
            '-c',
            (
                'import json, os, laser_ros, laser_train, sim_bridge; print(json.dumps({'
                '"files": [m.__file__ for m in (laser_ros, laser_train, sim_bridge)], '
                '"ament": os.environ.get("AMENT_PREFIX_PATH", "")}))'
            ),
        ],
        env,
        cwd=tmp_path,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    from colcon_core.python_install_path import get_python_install_path

    site = get_python_install_path('purelib', {'base': str(prefix)})
    for f in info['files']:
        assert Path(f).is_relative_to(site), (f, site)
    assert str(prefix) in info['ament'].split(os.pathsep)

    from sim_bridge.tools.rollout import loopback_env, private_domain_id

    node_env = loopback_env(private_domain_id(os.getpid() + 4099), base=env)
    r = _sourced(
        build['install'],
        [
            str(prefix / 'lib' / PKG / 'laser_policy_node'),
            '--ros-args',
            '-p',
            f'checkpoint:={tmp_path / "no-policy"}',
        ],
        node_env,
        cwd=tmp_path,
        timeout=180,
    )
    err = [ln for ln in r.stderr.splitlines() if ln.strip() and '[INFO]' not in ln]
    assert r.returncode == 1, r.stdout + r.stderr
    assert len(err) == 1 and err[0].startswith('error: ') and 'not found' in err[0], r.stderr
    assert 'READY' not in r.stdout


_LAUNCH_PROBE = r'''
import importlib.machinery, json, sys, types

class Action:
    def __init__(self, *args, **kw):
        self.args, self.kw = args, kw

mods = {n: types.ModuleType(n) for n in ('launch', 'launch.actions', 'launch.substitutions',
                                         'launch.event_handlers', 'launch.events')}
mods['launch'].LaunchDescription = Action
for name in ('DeclareLaunchArgument', 'ExecuteProcess', 'RegisterEventHandler', 'EmitEvent',
             'LogInfo'):
    setattr(mods['launch.actions'], name, type(name, (Action,), {}))
mods['launch.substitutions'].LaunchConfiguration = type('LaunchConfiguration', (Action,), {})
mods['launch.event_handlers'].OnProcessExit = type('OnProcessExit', (Action,), {})
mods['launch.events'].Shutdown = type('Shutdown', (Action,), {})
sys.modules.update(mods)
path = sys.argv[1]
mod = types.ModuleType('laser_rollout_launch')
mod.__file__ = path
importlib.machinery.SourceFileLoader(mod.__name__, path).exec_module(mod)
actions = mod.generate_launch_description().args[0]
procs = {a.kw['cmd'][0]: a.kw.get('additional_env') for a in actions
         if type(a).__name__ == 'ExecuteProcess'}
defaults = {a.args[0]: a.kw.get('default_value') for a in actions
            if type(a).__name__ == 'DeclareLaunchArgument'}
print(json.dumps({'procs': procs, 'checkpoint': defaults.get('checkpoint')}))
'''


def test_installed_launch_file_finds_the_installed_executables_and_policy(build, tmp_path):
    """The installed launch file, evaluated as `ros2 launch laser_ros laser_rollout.launch.py`
    evaluates it (stub `launch` modules: ROS 2's launch is not on the package index): the
    three nodes get <prefix>/lib/laser_ros first on their PATH, and the default checkpoint is
    the policy shipped in the installed laser_ros package."""
    prefix = _built(build)
    launch = prefix / 'share' / PKG / 'launch' / LAUNCH
    assert launch.read_bytes() == (REPO / 'laser_ros' / 'launch' / LAUNCH).read_bytes()
    probe = tmp_path / 'probe.py'
    probe.write_text(_LAUNCH_PROBE)
    r = _sourced(
        build['install'],
        [sys.executable, str(probe), str(launch)],
        dict(build['env']),
        cwd=tmp_path,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert set(got['procs']) == set(NODES)
    for exe, extra in got['procs'].items():
        assert extra and extra['PATH'].split(os.pathsep)[0] == str(prefix / 'lib' / PKG), (
            exe,
            extra,
        )
    ckpt = Path(got['checkpoint'])
    assert ckpt.is_relative_to(prefix) and (ckpt / 'policy.json').is_file(), ckpt


# slow: a second colcon build; the first is test_colcon_build_succeeds_without_fallbacks
@pytest.mark.slow
def test_symlink_install_build(colcon_base, tmp_path):
    """`colcon build --symlink-install` (setup.py develop in the build directory, which has no
    pyproject.toml: setup.py reads the configuration from the source directory): the same
    executables, marker, manifest and launch file, linked to the sources. With setuptools >= 80
    (outside colcon-core's own `setuptools<80`) `develop` has no `--editable` and colcon falls
    back to a plain install: then only the installed files are checked."""
    from importlib.metadata import version

    linked = int(version('setuptools').split('.')[0]) < 80
    b = _colcon_build(colcon_base, '--symlink-install')
    prefix = _built(b)
    assert "doesn't explicitly install" not in b['output'], b['output'][-4000:]
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).exists()
    manifest = prefix / 'share' / PKG / 'package.xml'
    assert manifest.read_bytes() == (b['src'] / 'package.xml').read_bytes()
    assert (prefix / 'share' / PKG / 'launch' / LAUNCH).exists()
    for exe in NODES:
        assert os.access(prefix / 'lib' / PKG / exe, os.X_OK)
    r = _sourced(
        b['install'],
        [sys.executable, '-c', 'import laser_ros; print(laser_ros.__file__)'],
        dict(b['env']),
        cwd=tmp_path,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    if linked:
        assert manifest.resolve() == b['src'] / 'package.xml'
        assert Path(r.stdout.split()[-1]).resolve().is_relative_to(b['src']), r.stdout
    else:
        assert Path(r.stdout.split()[-1]).is_relative_to(prefix), r.stdout
