"""SoftEnNet ablation harness: depth + lumen multi-task networks for colonoscopy.

Importing the package is light (no torch): the command line and ``softennet.predict`` rely on it.
The Python API (:mod:`softennet.api`: ``runs``, ``frames``, ``claims``, ``plan``, ``run_sweeps``,
``report``, ``export``, ``load_model``, ``export_mlflow``) is reachable from here, loaded on first
use: ``import softennet as sn; sn.runs("sweeps/smoke.yaml")``.

``report`` and ``export`` are also the names of the subpackage :mod:`softennet.report` and the
module :mod:`softennet.export`. As attributes of the package they are always the API functions
(:class:`_Package` keeps the import system from binding the submodules to them); the submodules
are imported as usual, by import statements (``from softennet.report.build import build_report``),
but not reached as attributes (``softennet.report.build``, or ``mock.patch("softennet.export.x")``).
"""
import sys
import types

from softennet.version import __version__  # noqa: F401 (the package's version)

API = ("runs", "frames", "claims", "plan", "run_sweeps", "report", "export", "load_model", "export_mlflow")
_SHADOWED = ("report", "export")  # API functions named like submodules of the package


class _Package(types.ModuleType):
    def __setattr__(self, name, value):
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            return  # the import system binding softennet.report / softennet.export: the API name wins
        super().__setattr__(name, value)


def __getattr__(name):
    if name in API:
        from softennet import api

        return getattr(api, name)
    raise AttributeError(f"module 'softennet' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *API})


sys.modules[__name__].__class__ = _Package
