"""tdoa: denoise, solve and report 5G-NR DL-TDOA positioning logs of UAVs.

The core library (everything but :mod:`tdoa_cli.cli`) imports without click or rich.
"""

#: The version, in one place: ``pyproject.toml`` reads it from here (``[tool.setuptools.dynamic]``,
#: without importing the package), so the installed metadata and every output's ``tdoa_version``
#: agree. A literal rather than ``importlib.metadata.version``, which costs every ``tdoa`` process
#: about 40 ms of imports (``email``, the metadata finders) before it does anything.
__version__ = "0.1.0"

__all__ = ["__version__"]
