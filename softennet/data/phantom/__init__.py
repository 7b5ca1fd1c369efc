"""The embedded colon phantom (docs/method.md#the-embedded-phantom): a procedural colon rendered into the SimCol3D layout.

Modules, one job each: :mod:`.options` (what to render, no torch), :mod:`.colon` (tube geometry),
:mod:`.trajectory` (camera path), :mod:`.texture` (wall albedo), :mod:`.march` (the renderer's ray
casting: plane march, coarse to fine), :mod:`.raycast` (camera-frame windows and the z-march, its
fallback and test reference), :mod:`.shading` (lights), :mod:`.render` (frames, files, cache).

``render_dataset``, ``ensure_phantom`` and ``default_cache_root`` are loaded on first access, so
importing this package (or its options, ``options_from_config`` among them) does not import torch.
"""
from softennet.data.phantom.options import PhantomOptions, PhantomOptionsError, options_from_config, options_hash

_LAZY = ("render_dataset", "ensure_phantom", "default_cache_root", "OutputNotEmptyError")

__all__ = ["PhantomOptions", "PhantomOptionsError", "options_from_config", "options_hash", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        from softennet.data.phantom import render

        return getattr(render, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
