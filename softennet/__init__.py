"""SoftEnNet ablation harness: depth + lumen multi-task networks for colonoscopy.

Importing the package is light (no torch): the command line and ``softennet.deployment.predict`` rely on it.
The Python API (:mod:`softennet.api`: ``runs``, ``frames``, ``claims``, ``plan``, ``run_sweeps``,
``report``, ``export``, ``load_model``, ``export_mlflow``) is reachable from here, loaded on first
use: ``import softennet as sn; sn.runs("sweeps/smoke.yaml")``.

``report`` is also the name of the subpackage :mod:`softennet.report`. As an attribute of the
package it is always the API function (:class:`_Package` keeps the import system from binding the
subpackage to it); the subpackage's modules are imported as usual, by import statements
(``from softennet.report.build import build_report``), but not reached as attributes
(``softennet.report.build``, or ``mock.patch("softennet.report.build.x")``). ``export`` is the API
function; the exporter module is :mod:`softennet.deployment.export`.

The package's folders are its layers (docs/INTERFACES.md): :mod:`softennet.evaluation` (metrics,
per-frame tables, re-evaluating a run), :mod:`softennet.training` (the trainer and what only it
uses), :mod:`softennet.deployment` (ONNX export, int8, onnxruntime, the torch-free ``predict``),
beside ``data``, ``geometry``, ``nets``, ``sweep``, ``report`` and ``commands``; the modules left at
the top level are shared by several of them.
"""
import sys
import types

from softennet.version import __version__  # noqa: F401 (the package's version)

API = ("runs", "frames", "claims", "plan", "run_sweeps", "report", "export", "load_model", "export_mlflow")
_SHADOWED = ("report",)  # API functions named like subpackages of the package


class _Package(types.ModuleType):
    def __setattr__(self, name, value):
        if name in _SHADOWED and isinstance(value, types.ModuleType):
            return  # the import system binding softennet.report: the API name wins
        super().__setattr__(name, value)


def __getattr__(name):
    if name in API:
        from softennet import api

        return getattr(api, name)
    raise AttributeError(f"module 'softennet' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *API})


sys.modules[__name__].__class__ = _Package
