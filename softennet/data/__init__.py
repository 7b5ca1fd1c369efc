"""Data: image I/O (OpenImageIO), dataset readers, the phantom renderer and training pairs.

Kept light on purpose: import the submodules you need (``softennet.data.images`` is torch-free and
used by ``softennet predict``; ``softennet.data.pairs`` pulls in torch).
"""
