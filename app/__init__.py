"""UWB commissioning tool: device calibration, topology discovery and uncertainty for DW1000 RTLS."""

import os as _os

# The solver's matrices are small (3 x 3 blocks, tens of unknowns per factorisation): threaded
# BLAS only adds contention on a field laptop, up to ten times slower on a busy 2-core machine.
# Set before numpy is first imported; an explicit setting by the user wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")



def _version() -> str:
    """The version in pyproject.toml (the one source of truth).

    A source tree reads pyproject.toml beside the package; a frozen bundle reads the copy the
    build wrote (app/_version.txt); an installed wheel asks its metadata.
    """
    here = _os.path.dirname(_os.path.abspath(__file__))
    pyproject = _os.path.join(_os.path.dirname(here), "pyproject.toml")
    try:
        with open(pyproject, "rb") as f:
            import tomllib

            return str(tomllib.load(f)["project"]["version"])
    except (OSError, KeyError, ValueError, ImportError):
        pass
    try:
        with open(_os.path.join(here, "_version.txt"), encoding="ascii") as f:
            return f.read().strip()
    except OSError:
        pass
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("uwb-commissioning")
    except (ImportError, PackageNotFoundError):
        return "0+unknown"


__version__ = _version()
