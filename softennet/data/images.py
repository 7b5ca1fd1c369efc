"""Image files through OpenImageIO: 8/16-bit PNG and float EXR, and the depth-PNG codec. No torch here.

Arrays are always ``(H, W, C)`` numpy arrays, as stored (``uint8``, ``uint16``; EXR as
``float32``). Writes go to a temporary file in the target folder and are moved into place with
``os.replace``, so an interrupted write never leaves a half-written image.

Two OpenImageIO 3.2 pitfalls handled here (docs/method.md#image-files):

- ``ImageOutput.write_image`` given a 2-D ``(H, W)`` array writes scrambled pixels without an
  error; every array goes to OIIO as ``(H, W, C)``.
- PNG alpha is associated (premultiplied) by default on read and write; we ask for unassociated
  alpha both ways so RGBA values round-trip and dropping alpha leaves the stored RGB.

Depth PNGs hold z-depth codes over a 0..20 cm range, in one of two conventions:

- SimCol3D (also the phantom and ``softennet predict``): 65280 codes per 20 cm,
  ``depth_cm = code / 65280 * 20``; :func:`encode_depth` writes it, :func:`decode_depth` reads it.
- UCL 2019: the full range of the file's bit depth, ``depth_cm = code / max_code * 20`` (255 for
  8-bit, 65535 for 16-bit files); :func:`decode_ucl_depth` reads it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Optional, Union

import numpy as np
import OpenImageIO as oiio

from softennet.errors import DataError
from softennet.runfiles import atomic_write

PathLike = Union[str, os.PathLike]

_OIIO_TYPES = {np.dtype(np.uint8): oiio.UINT8, np.dtype(np.uint16): oiio.UINT16,
               np.dtype(np.float16): oiio.HALF, np.dtype(np.float32): oiio.FLOAT}
_STORED = {"uint8": np.uint8, "uint16": np.uint16, "half": np.float32, "float": np.float32}


class ImageReadError(DataError):
    """An image that is missing, unreadable, truncated or stored in an unexpected format."""


class ImageWriteError(DataError):
    """An image that could not be written (bad array or failing writer)."""


def _unassociated() -> "oiio.ImageSpec":
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    return cfg


def read_image(path: PathLike, allowed: Optional[Iterable[type]] = None) -> np.ndarray:
    """Read an image as stored: ``(H, W, C)`` uint8 / uint16 (PNG) or float32 (EXR).

    Args:
        path: image file.
        allowed: numpy dtypes accepted (e.g. ``(np.uint8, np.uint16)``); any other stored format
            raises. ``None`` accepts 8/16-bit integers and half/float.

    Raises:
        ImageReadError: naming the file, when it is missing, not an image, truncated, or of an
        unexpected bit depth.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"{path}: image file does not exist")
    oiio.geterror()  # drop stale global messages so the one we report is about this file
    inp = oiio.ImageInput.open(str(path), _unassociated())
    if inp is None:
        raise ImageReadError(f"{path}: cannot read image ({_clean(oiio.geterror())})")
    try:
        spec = inp.spec()
        fmt = str(spec.format)
        if fmt not in _STORED:
            raise ImageReadError(f"{path}: unexpected pixel format {fmt} (expected 8- or 16-bit PNG, or float EXR)")
        dtype = np.dtype(_STORED[fmt])
        if allowed is not None and dtype not in {np.dtype(a) for a in allowed}:
            want = ", ".join(sorted(np.dtype(a).name for a in allowed))
            raise ImageReadError(f"{path}: unexpected bit depth: stored as {fmt}, expected {want}")
        read_fmt = oiio.FLOAT if fmt == "half" else spec.format
        pixels = inp.read_image(read_fmt)
        if pixels is None:
            raise ImageReadError(f"{path}: truncated or corrupt image ({_clean(inp.geterror())})")
    finally:
        inp.close()
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.shape != (spec.height, spec.width, spec.nchannels):
        raise ImageReadError(f"{path}: read {pixels.shape}, expected {(spec.height, spec.width, spec.nchannels)}")
    return np.ascontiguousarray(pixels.astype(dtype, copy=False))


def image_size(path: PathLike) -> tuple[int, int]:
    """(H, W) of an image file from its header."""
    path = Path(path)
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageReadError(f"{path}: cannot read image ({_clean(oiio.geterror())})")
    try:
        return inp.spec().height, inp.spec().width
    finally:
        inp.close()


def read_rgb(path: PathLike) -> np.ndarray:
    """8/16-bit PNG as ``(H, W, 3)`` (alpha dropped, grey replicated), dtype as stored."""
    img = read_image(path, allowed=(np.uint8, np.uint16))
    c = img.shape[2]
    if c == 1 or c == 2:  # grey (+ alpha)
        return np.repeat(img[..., :1], 3, axis=2)
    if c in (3, 4):
        return np.ascontiguousarray(img[..., :3])
    raise ImageReadError(f"{path}: {c} channels, expected grey, RGB or RGBA")


def read_grey(path: PathLike, bits: Optional[Iterable[int]] = (8, 16)) -> np.ndarray:
    """Single-channel integer image (depth codes) as ``(H, W)``; an RGB(A) file gives channel 0.

    ``bits`` lists the accepted bit depths; another stored depth raises :class:`ImageReadError`.
    """
    allowed = [{8: np.uint8, 16: np.uint16}[b] for b in bits] if bits else (np.uint8, np.uint16)
    img = read_image(path, allowed=allowed)
    return img[..., 0]


def max_code(array: np.ndarray) -> int:
    """Largest code of an integer image dtype (255 or 65535)."""
    return int(np.iinfo(array.dtype).max)


def to_float(array: np.ndarray) -> np.ndarray:
    """Integer image -> float32 in [0, 1] (divided by the dtype's maximum)."""
    if array.dtype.kind == "f":
        return array.astype(np.float32, copy=False)
    return array.astype(np.float32) / max_code(array)


def _clean(msg: str) -> str:
    return " ".join(msg.split()) or "no details from OpenImageIO"


def _as_hwc(array: np.ndarray, path: Path) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim == 2:
        array = array[..., None]  # the 2-D write pitfall: always (H, W, C)
    if array.ndim != 3 or array.shape[2] not in (1, 2, 3, 4) or min(array.shape[:2]) < 1:
        raise ImageWriteError(f"{path}: expected an (H, W) or (H, W, C<=4) array, got shape {array.shape}")
    return np.ascontiguousarray(array)


def _write(path: PathLike, array: np.ndarray, oiio_type) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w, c = array.shape
    spec = oiio.ImageSpec(w, h, c, oiio_type)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    if path.suffix.lower() == ".exr":
        spec.attribute("compression", "zip")

    def write(tmp: str) -> None:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise ImageWriteError(f"{path}: no OpenImageIO writer ({_clean(oiio.geterror())})")
        try:
            ok = out.open(tmp, spec) and out.write_image(array)
            if not ok:
                raise ImageWriteError(f"{path}: write failed ({_clean(out.geterror())})")
        finally:
            out.close()

    # same folder (the rename stays atomic) and same extension (OIIO picks the writer from it)
    atomic_write(path, write, keep_suffix=True)
    return path


def write_png(path: PathLike, array: np.ndarray) -> Path:
    """Write a uint8 or uint16 ``(H, W)`` / ``(H, W, C)`` array as an 8- or 16-bit PNG, atomically."""
    path = Path(path)
    array = _as_hwc(array, path)
    if array.dtype not in (np.uint8, np.uint16):
        raise ImageWriteError(f"{path}: PNG needs uint8 or uint16 pixels, got {array.dtype} "
                              "(scale floats yourself, e.g. (x * 255).round().astype(np.uint8))")
    return _write(path, array, _OIIO_TYPES[array.dtype])


def write_exr(path: PathLike, array: np.ndarray) -> Path:
    """Write a float ``(H, W)`` / ``(H, W, C)`` array as a float32 OpenEXR file, atomically."""
    path = Path(path)
    array = _as_hwc(array, path)
    if array.dtype.kind != "f":
        raise ImageWriteError(f"{path}: EXR needs float pixels, got {array.dtype}")
    return _write(path, array.astype(np.float32, copy=False), oiio.FLOAT)


# ---------------------------------------------------------------------------------------------
# depth codes

DEPTH_RANGE_CM = 20.0           # both conventions encode 0..20 cm
SIMCOL_DEPTH_CODES = 65280      # SimCol3D: this code is 20 cm
SIMCOL_CM_PER_CODE = DEPTH_RANGE_CM / SIMCOL_DEPTH_CODES
MAX_DEPTH_CODE = 65535          # the largest 16-bit code: 20.08 cm in the SimCol3D convention


def encode_depth(depth_cm: np.ndarray) -> np.ndarray:
    """Depth in cm, any shape -> uint16 SimCol3D codes of the same shape.

    ``code = round(depth_cm / 20 * 65280)`` in float64 (ties to even), clipped to ``[0, 65535]``:
    negative depth gives 0, anything beyond 20.08 cm gives 65535, NaN gives 0 (no depth).
    """
    code = np.round(np.asarray(depth_cm, dtype=np.float64) / DEPTH_RANGE_CM * SIMCOL_DEPTH_CODES)
    code = np.where(np.isnan(code), 0.0, code)
    return np.clip(code, 0, MAX_DEPTH_CODE).astype(np.uint16)


def decode_depth(codes: np.ndarray, cm_per_code: float = SIMCOL_CM_PER_CODE) -> np.ndarray:
    """Integer depth codes, any shape -> float32 depth in cm, ``code * cm_per_code`` (in float32).

    The default scale is SimCol3D's (20 / 65280 cm per code); a reader that knows a file's
    convention passes its scale (:func:`ucl_cm_per_code` for UCL 2019).
    """
    return np.asarray(codes).astype(np.float32) * np.float32(cm_per_code)


def ucl_cm_per_code(bits: int) -> float:
    """UCL 2019's scale for a file of ``bits`` (8 or 16) bits: 20 cm over the largest code."""
    if bits not in (8, 16):
        raise ValueError(f"UCL 2019 depth is 8- or 16-bit, got {bits}-bit")
    return DEPTH_RANGE_CM / (2 ** bits - 1)


def decode_ucl_depth(codes: np.ndarray) -> np.ndarray:
    """uint8 / uint16 UCL 2019 depth codes -> float32 cm: ``code / max_code * 20`` (max_code 255 or 65535)."""
    codes = np.asarray(codes)
    if codes.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"UCL 2019 depth codes are uint8 or uint16, got {codes.dtype}")
    return decode_depth(codes, ucl_cm_per_code(8 * codes.dtype.itemsize))
