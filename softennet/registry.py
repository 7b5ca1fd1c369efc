"""The names of every extension point, in one torch-free place: datasets, pathway kinds, executors,
camera models.

Each :class:`Registry` maps a name to an :class:`Entry`: the implementation as a ``"module:attribute"``
path, imported on first use (so configuration, sweep validation and the command line read the names
without importing torch), and a few plain facts the other layers need (a title for the report, which
configuration keys apply, ...). Configuration validation (``softennet/config.py``), sweep specs
(``softennet/sweep/spec.py``), the CLI's choices, the report's provenance and ``softennet data info``
read the names from here, and the implementations look themselves up here; a test checks that no
layer names one that no registry holds (``tests/test_registry.py``).

Adding a dataset reader is one new module with its reader and its layout test, plus one
``DATASETS.register`` call below (docs/INTERFACES.md "registry").
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Iterator, Mapping

from softennet.errors import UserError


class RegistryError(UserError, ValueError):
    """A name that no registry holds; the message lists the names it knows."""


def load_target(target: str) -> Any:
    """The object a ``"module:attribute"`` path names (importing the module)."""
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


@dataclass(frozen=True)
class Entry:
    """One registered name: ``target`` is the implementation (``"module:attribute"``), ``facts`` the
    plain values other layers read (see each registry's comment for its keys)."""

    name: str
    target: str
    facts: Mapping[str, Any] = field(default_factory=dict)

    def load(self) -> Any:
        """The implementation (imports its module on first use)."""
        return load_target(self.target)

    def fact(self, key: str) -> Any:
        """The fact ``key`` (a ``KeyError`` naming the entry when it has none: a registry bug)."""
        if key not in self.facts:
            raise KeyError(f"registry entry {self.name!r} has no fact {key!r} (has: {', '.join(self.facts)})")
        return self.facts[key]


class Registry:
    """Names of one extension point (``kind``, e.g. ``"dataset"``), in registration order."""

    def __init__(self, kind: str, facts: Mapping[str, Any] | None = None):
        self.kind = kind
        self.defaults = dict(facts or {})  # every entry's facts, unless its registration says otherwise
        self._entries: dict[str, Entry] = {}

    def register(self, name: str, target: str, **facts: Any) -> Entry:
        """Add ``name`` implemented by ``target`` (``"module:attribute"``); ``facts`` override the
        registry's defaults. A name registered twice, or a fact the registry does not know, is an error."""
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is registered already")
        if ":" not in target:
            raise ValueError(f"{self.kind} {name!r}: target must be 'module:attribute', got {target!r}")
        unknown = sorted(set(facts) - set(self.defaults))
        if unknown:
            raise ValueError(f"{self.kind} {name!r}: unknown facts {unknown} (known: {', '.join(self.defaults)})")
        entry = Entry(name, target, MappingProxyType({**self.defaults, **facts}))
        self._entries[name] = entry
        return entry

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests that register a name for a while)."""
        self.get(name)
        del self._entries[name]

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        return tuple(self._entries)

    def get(self, name: Any, where: str = "") -> Entry:
        """The entry of ``name``; otherwise a :class:`RegistryError` starting with ``where`` (the key or
        option that named it) and listing the known names."""
        entry = self._entries.get(name) if isinstance(name, str) else None
        if entry is None:
            prefix = f"{where}: " if where else ""
            raise RegistryError(f"{prefix}unknown {self.kind} {name!r}: expected one of {', '.join(self._entries)}")
        return entry

    def check(self, name: Any, where: str = "") -> str:
        """``name`` when registered (for validators), else :class:`RegistryError`."""
        return self.get(name, where).name

    def load(self, name: str, where: str = "") -> Any:
        """The implementation of ``name``."""
        return self.get(name, where).load()

    def with_fact(self, key: str, value: Any = True) -> tuple[str, ...]:
        """The names whose fact ``key`` equals ``value``."""
        return tuple(n for n, e in self._entries.items() if e.facts.get(key) == value)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[Entry]:
        return iter(tuple(self._entries.values()))

    def validator(self, where: str) -> Callable[[Any], str]:
        """A pydantic ``AfterValidator`` function: the name, or a ValueError listing the known ones."""
        def check(name: Any) -> str:
            if name not in self._entries:
                raise ValueError(f"unknown {self.kind} {name!r}: expected one of {', '.join(self._entries)}")
            return name

        check.__name__ = f"check_{self.kind.replace(' ', '_')}"
        check.__doc__ = f"{where}: a registered {self.kind}"
        return check


# ---------------------------------------------------------------------------------------------
# datasets: the data layouts a run trains or evaluates on (data.dataset, eval_on[].dataset, --layout).
# target: the reader, ``reader(root, check="header") -> list[softennet.data.readers.Sequence]``.
# detect: ``"module:attribute"`` of ``looks_like(root: Path) -> bool`` (is root a folder (or file) in
#   this layout?); detection tries the datasets by ``detect_rank``, lowest first (plain frames, which
#   accept any folder of images, last).
# readable: the detected layouts this dataset reads besides its own (SimCol3D reads the phantom,
#   which is SimCol3D plus a manifest).
# renders: without data.root the dataset is rendered into the cache (the phantom), no folder needed.
# user_camera: data.camera and data.frame_range apply (plain frames bring no camera of their own); the
#   reader then also takes ``camera=, frame_range=, cache_root=`` (softennet.data.readers.read_frames).
# takes_video: data.root may be a video file.
# title / description: the report's short and long names (provenance).

DATASETS = Registry("dataset", facts={"detect": None, "detect_rank": 5, "readable": (), "renders": False,
                                      "user_camera": False, "takes_video": False, "title": None, "description": None})
DATASETS.register("phantom", "softennet.data.readers:read_phantom", detect="softennet.data.readers:is_phantom",
                  detect_rank=0, renders=True, title="phantom",
                  description="embedded phantom (procedural colon rendered by softennet, not UCL 2019)")
DATASETS.register("ucl2019", "softennet.data.readers:read_ucl2019", detect="softennet.data.readers:is_ucl2019",
                  detect_rank=2, title="UCL 2019",
                  description="UCL 2019 synthetic colon (Rau et al. 2019), SoftEnNet split")
DATASETS.register("simcol3d", "softennet.data.readers:read_simcol3d", detect="softennet.data.readers:is_simcol3d",
                  detect_rank=1, readable=("phantom",), title="SimCol3D", description="SimCol3D (UCL, EndoVis 2022)")
DATASETS.register("frames", "softennet.data.readers:read_frames", detect="softennet.data.readers:is_frames",
                  detect_rank=9, user_camera=True, takes_video=True, title="frames", description="frames data")

# ---------------------------------------------------------------------------------------------
# pathway kinds between the two decoders (model.pathway); NO_PATHWAY is the baselines' word for none.
# target: the layer class, ``Layer(channels)``, ``forward(x, guidance, alpha)`` (softennet/nets/pathways.py).

NO_PATHWAY = "none"
PATHWAYS = Registry("pathway kind", facts={"title": None})
PATHWAYS.register("conv", "softennet.nets.pathways:SimplePathwayLayer", title="simple pathways (conv3x3)")
PATHWAYS.register("pac", "softennet.nets.pathways:TFGLayer", title="task-specific feature guidance (PAC)")


def pathway_kinds() -> tuple[str, ...]:
    """Every value ``model.pathway`` takes: :data:`NO_PATHWAY` and the registered kinds."""
    return (NO_PATHWAY, *PATHWAYS.names())


# ---------------------------------------------------------------------------------------------
# executors of a sweep (--executor). target: ``factory(workers, address, ray_local, ray_cpus, resources)
# -> Executor`` (softennet/sweep/executors.py). parallel: runs several variants at once (--workers).

EXECUTORS = Registry("executor", facts={"parallel": True})
EXECUTORS.register("inline", "softennet.sweep.executors:inline_executor", parallel=False)
EXECUTORS.register("local", "softennet.sweep.executors:local_executor")
EXECUTORS.register("ray", "softennet.sweep.executors:ray_executor")

# ---------------------------------------------------------------------------------------------
# camera models (data.camera.model, data.phantom.camera, manifest.json's camera, Sequence.model).
# target: the model's kernels, a softennet.geometry.cameras.CameraKernels (project / unproject).
# params: the parameters of cam[4:6] the model uses (xi, alpha), which a pinhole camera has none of.

CAMERAS = Registry("camera model", facts={"params": ()})
CAMERAS.register("pinhole", "softennet.geometry.cameras:PINHOLE")
CAMERAS.register("double_sphere", "softennet.geometry.cameras:DOUBLE_SPHERE", params=("xi", "alpha"))

REGISTRIES = {"datasets": DATASETS, "pathways": PATHWAYS, "executors": EXECUTORS, "cameras": CAMERAS}
