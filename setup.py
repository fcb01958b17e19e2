"""Shim for colcon; pip builds through pyproject.toml's [build-system] exactly as without it.

colcon's ament_python build (package.xml; colcon-ros on colcon-core's Python build) needs a
``setup.py``: it runs it for ``--help-commands``, ``egg_info``, ``build`` and ``install``.
Everything else is configured in pyproject.toml (metadata, packages, console scripts, the ROS
data files) and setup.cfg (``lib/laser_ros/`` for the scripts, where ``ros2 run`` looks).

Two adjustments, both for colcon only:

* ``colcon build --symlink-install`` runs ``setup.py develop`` in its build directory, where it
  symlinks setup.py, setup.cfg, the packages and the data files but not pyproject.toml: there,
  the configuration is read from the source directory (this file's real location).
* colcon-python-setup-py reads the configured distribution back through ``repr()`` and
  ``ast.literal_eval()``; setuptools keeps pyproject.toml's ``requires-python`` as a
  ``SpecifierSet``, whose repr is no literal, and colcon fails with "invalid syntax"
  (colcon/colcon-python-setup-py issues 33 and 56). The distribution below keeps the same value
  as a string, still marked as coming from pyproject.toml (setuptools' private ``_static.Str``
  where it exists), so the wheel's metadata is unchanged (``Requires-Python: >=3.10``, no
  ``Dynamic:`` field).
"""

import os

from setuptools import setup
from setuptools.dist import Distribution

try:
    from setuptools._static import Str as _Str  # newer setuptools: marks pyproject.toml values
except ImportError:  # older setuptools: no such marking, plain strings
    _Str = str

_SOURCE = os.path.dirname(os.path.realpath(__file__))
_PYPROJECT = os.path.join(_SOURCE, 'pyproject.toml')


class _Distribution(Distribution):
    def parse_config_files(self, filenames=None, ignore_option_errors=False):
        if (
            filenames is None
            and not os.path.exists('pyproject.toml')
            and os.path.exists(_PYPROJECT)
        ):  # colcon --symlink-install: see above
            # read from the source directory: pyproject.toml's relative paths are the source's
            # (colcon mirrors each of them here as a symlink)
            filenames = [os.path.abspath(f) for f in self.find_config_files()] + [_PYPROJECT]
            cwd = os.getcwd()
            os.chdir(_SOURCE)
            try:
                super().parse_config_files(filenames, ignore_option_errors)
            finally:
                os.chdir(cwd)
        else:
            super().parse_config_files(filenames, ignore_option_errors)
        for obj in (self, self.metadata):
            value = getattr(obj, 'python_requires', None)
            if value is not None and not isinstance(value, str):
                obj.python_requires = _Str(str(value))


setup(distclass=_Distribution)
