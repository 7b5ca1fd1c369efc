"""Training pairs: (target, source) frames of one sequence with depth, lumen, camera and pose.

``PairDataset(data_cfg, split)`` yields dicts (docs/INTERFACES.md):

- ``target``, ``source``: (3, H, W) float32 in [0, 1], resized to ``(data.height, data.width)``
  (bilinear with antialiasing, ``align_corners=False``: pixel centres map as
  ``u1 = (u0 + 0.5) * W1/W0 - 0.5``, the mapping :func:`scale_cam` applies to the intrinsics);
- ``depth_target``, ``depth_source``: (1, H, W) float32 cm, zeros where unknown; resized with
  ``nearest-exact`` so valid and invalid depths never mix; ``has_depth``: bool tensor;
- ``lumen_target``, ``lumen_source``: (H, W) int64, 1 where depth >= the 95th percentile of that
  frame's valid depths (computed on the resized depth; docs/method.md#samples-and-lumen-labels), 0
  elsewhere, -1 where unknown;
- ``cam``: (6,) float32 for (H, W); ``T_t2s``: (4, 4) float32 ``inv(P_s) @ P_t`` from the
  camera-to-world poses (identity when unknown); ``has_pose``: bool tensor; ``index``: int;
- ``source_after``: bool tensor, True when the source frame comes after the target in time (the pose
  network reads the two frames in time order, see :meth:`softennet.nets.softennet.SoftEnNet.pose`).

Pairs. Every target frame appears once per epoch. A target's sources are the frames
``data.frame_step`` before and after it **in the same index run**. Where both exist the dataset
alternates deterministically: item ``i`` in epoch ``e`` takes the earlier neighbour when
``(i + e)`` is even and the later one otherwise, so each target is paired with both sides across
epochs and half the items of any epoch look each way (``set_epoch`` is called by the training loop).
Train and val keep only targets that have both neighbours (UCL 2019: the first and last frame of each
run are dropped, docs/method.md#ucl-2019); test keeps every frame with at least one neighbour.

Splits. UCL 2019: the published lists (docs/method.md#ucl-2019). SimCol3D / phantom / frames: ``data.val_sequences`` /
``data.test_sequences`` when set, else the phantom manifest's ``splits``, else the last sequence is
test and the one before it val (with two sequences: no val; with one: test only). Explicit lists
always win; a sequence in both explicit val and test lists is an error (a manifest may share
sequences between splits: the phantom does so for smoke sets of fewer than 3 sequences).

Flips. With ``data.hflip``, training items of a sequence that :func:`flip_allowed` admits (a pinhole
camera whose principal point is centred, ``|cx - (W-1)/2| <= 0.51`` px; never a double sphere, never
an off-centre principal point) are mirrored with probability 1/2, drawn from a generator seeded by
``(seed, epoch, index)``: target, source, depths, lumen and camera flip together and the pose becomes
``S T S`` with ``S = diag(-1, 1, 1, 1)``.

Hidden labels. With ``data.train_labels: none`` the train and val items carry no ground truth, as
a user's video would: depth zeros and ``has_depth`` False, lumen -1, identity pose and ``has_pose``
False. The test split keeps the dataset's truth, for evaluation.

Lumen labels from another run. With ``data.lumen_labels`` the train and val items take their lumen
labels from that run's pseudo-label masks (:mod:`softennet.data.labels`, resized nearest to
``(H, W)``) instead of the dataset's; depth and pose follow ``data.train_labels`` as before, and the
test split keeps the dataset's truth.

Decoding. Each frame is decoded, resized and labelled once per dataset and kept as tensors
(:class:`FrameCache`, up to ``data.frame_cache_mb`` MiB; frames beyond it are decoded per item), so an
epoch after the first reads no image file. Items are copies: changing one never changes the cache.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from softennet.data import labels as L, readers as R
from softennet.errors import DataError, UserError
from softennet.events import ProgressFn
from softennet.geometry.cameras import scale_cam
from softennet.geometry.pose import invert_pose
from softennet.registry import DATASETS

SPLITS = ("train", "val", "test")
LUMEN_PERCENTILE = 95.0
VALID_DEPTH_MIN = 1e-3  # cm; the valid-GT floor of docs/method.md#depth-metrics
_FLIP = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))


# ---------------------------------------------------------------------------------------------
# pure helpers


def default_cache_root(data_cfg) -> Path:
    """Phantom cache root: ``data.cache_dir``, else the phantom's own default
    (``$SOFTENNET_CACHE`` or ``~/.cache/softennet/phantom``), so every caller finds the same folder."""
    if data_cfg.cache_dir:
        return Path(data_cfg.cache_dir).expanduser()
    # the package loads its renderer (torch) for this name on first access
    from softennet.data.phantom import default_cache_root as phantom_default

    return Path(phantom_default())


def resolve_root(data_cfg) -> Path:
    """The data folder: ``data.root``, or for the phantom with no root, the rendered cache folder."""
    if data_cfg.root:
        return Path(data_cfg.root).expanduser()
    if data_cfg.dataset == "phantom":
        # the package loads its renderer (torch) for this name on first access
        from softennet.data.phantom import ensure_phantom, options_from_config

        return Path(ensure_phantom(options_from_config(data_cfg.phantom), default_cache_root(data_cfg)))
    what = "the folder holding its files" + (", or a video file" if DATASETS.get(data_cfg.dataset).fact("takes_video")
                                             else "")
    raise UserError(f"data.root: required for dataset {data_cfg.dataset!r} ({what})")


def percentile(values: torch.Tensor, q: float) -> torch.Tensor:
    """``q``-th percentile of a tensor's values with linear interpolation, as a float64 scalar tensor.

    numpy's partition-based percentile (no element limit, unlike ``torch.quantile`` above 2**24
    elements, and several times faster than a full sort here); the data path is on the CPU anyway.
    """
    if values.numel() == 0:
        raise ValueError("percentile of an empty tensor")
    flat = values.detach().reshape(-1).cpu().numpy().astype(np.float64, copy=False)
    return torch.tensor(np.percentile(flat, q), dtype=torch.float64)


def lumen_from_depth(depth: torch.Tensor, q: float = LUMEN_PERCENTILE) -> torch.Tensor:
    """Lumen labels from z-depth (docs/method.md#samples-and-lumen-labels).

    Args:
        depth: (H, W) depth in cm; values <= 1e-3 or non-finite are unknown.
        q: percentile of the frame's valid depths at and above which a pixel is lumen.

    Returns:
        (H, W) int64: 1 lumen, 0 wall, -1 unknown (all -1 when no depth is valid).
    """
    valid = torch.isfinite(depth) & (depth > VALID_DEPTH_MIN)
    out = torch.full(depth.shape, -1, dtype=torch.int64)
    if not valid.any():
        return out
    thr = percentile(depth[valid], q)
    out[valid] = (depth[valid].to(torch.float64) >= thr).to(torch.int64)
    return out


def evenly_spaced(n: int, k: Optional[int]) -> np.ndarray:
    """Deterministic subset of ``k`` of ``range(n)``, evenly spaced (all when ``k`` is None or >= n)."""
    if k is None or k >= n:
        return np.arange(n)
    if k <= 0:
        raise UserError(f"max_train_pairs / max_eval_frames: must be positive, got {k}")
    return (np.arange(k) * n) // k


def _default_split(seqs: list[R.Sequence], layout: str, manifest: Optional[dict]) -> dict[str, list[str]]:
    names = [s.name for s in seqs]
    if layout == "ucl2019":
        val = [n for n in names if n in R.UCL_VAL]
        test = [n for n in names if n in R.UCL_TEST]
        return {"val": val, "test": test, "train": [n for n in names if n not in val and n not in test]}
    splits = (manifest or {}).get("splits")
    if splits:
        out = {k: list(splits.get(k, [])) for k in ("val", "test")}
        held = set(out["val"]) | set(out["test"])
        out["train"] = list(splits["train"]) if "train" in splits else [n for n in names if n not in held]
        return out
    test = names[-1:]
    val = names[-2:-1] if len(names) >= 3 else []
    return {"val": val, "test": test, "train": [n for n in names if n not in val and n not in test]}


def split_sequences(seqs: list[R.Sequence], data_cfg, layout: str,
                    manifest: Optional[dict] = None) -> dict[str, list[R.Sequence]]:
    """Assign sequences to train/val/test (see the module docstring for the rules)."""
    by_name = {s.name: s for s in seqs}
    split = _default_split(seqs, layout, manifest)
    for key in ("val", "test"):
        explicit = getattr(data_cfg, f"{key}_sequences")
        if explicit is not None:
            unknown = [n for n in explicit if n not in by_name]
            if unknown:
                raise UserError(f"data.{key}_sequences: unknown sequences {unknown}; "
                                f"available: {', '.join(by_name)}")
            split[key] = list(explicit)
    if data_cfg.val_sequences is not None or data_cfg.test_sequences is not None:
        held = set(split["val"]) | set(split["test"])
        split["train"] = [n for n in by_name if n not in held]
    both = sorted(set(split["val"]) & set(split["test"]))
    # the phantom's manifest may share sequences on purpose (a smoke set with < 3 sequences)
    if both and (data_cfg.val_sequences is not None or data_cfg.test_sequences is not None):
        raise UserError(f"data.val_sequences / data.test_sequences: {both} are in both val and test")
    for key in SPLITS:
        unknown = [n for n in split[key] if n not in by_name]
        if unknown:
            where = "manifest.json splits" if manifest and manifest.get("splits") else "split"
            raise DataError(f"{where}: {key} names sequences {unknown} that the data folder does not have")
    return {key: [by_name[n] for n in split[key]] for key in SPLITS}


def pair_items(seqs: list[R.Sequence], split: str, step: int) -> list[tuple[int, int, tuple[int, ...]]]:
    """``(sequence index, target position, source positions)`` for every target of the split.

    Sources are the positions ``step`` before/after the target in the same run; train and val keep
    targets with both, test every target with at least one.
    """
    if step < 1:
        raise UserError(f"data.frame_step: must be >= 1, got {step}")
    need_both = split != "test"
    items = []
    for si, seq in enumerate(seqs):
        for run in seq.runs:
            for j, pos in enumerate(run):
                srcs = tuple(run[j + d] for d in (-step, step) if 0 <= j + d < len(run))
                if len(srcs) == 2 or (srcs and not need_both):
                    items.append((si, pos, srcs))
    return items


def resize_image(img: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(C, H0, W0) -> (C, H, W) bilinear, antialiased when shrinking, align_corners=False (how every
    frame reaches the network)."""
    if tuple(img.shape[-2:]) == size:
        return img
    out = F.interpolate(img[None], size=size, mode="bilinear", align_corners=False, antialias=True)[0]
    return out.clamp_(0, 1)


def resize_nearest(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(1, H0, W0) -> (1, H, W) by nearest-exact (pixel-centre aligned, never mixes valid and invalid):
    depth, and label masks given as float."""
    if tuple(depth.shape[-2:]) == size:
        return depth
    return F.interpolate(depth[None], size=size, mode="nearest-exact")[0]


FLIP_CX_TOLERANCE = 0.51  # px: how far from (W-1)/2 a principal point may be and still count as centred


def flip_allowed(model: str, cam, width: int) -> bool:
    """Whether frames of this camera may be mirrored left-right: only a pinhole whose principal point
    is centred, ``|cx - (W-1)/2| <= FLIP_CX_TOLERANCE`` px (``cam`` (6,) in pixels of ``width``-wide
    frames; half a pixel of slack admits the ``cx = W/2`` convention).

    A mirrored off-centre camera is another camera (``cx -> W-1-cx``): the network would see two
    principal points in one data set. No double-sphere data set is mirrored, centred or not (the
    paper flips none of its wide-angle video; the phantom's double-sphere sets never were).
    """
    return model == "pinhole" and abs(float(cam[2]) - (width - 1) / 2) <= FLIP_CX_TOLERANCE


class FrameCache:
    """Decoded frames of one dataset, ``(image (3, H, W) float32, depth (1, H, W) float32 cm, lumen
    (H, W) int8, has_depth)`` by ``(sequence index, position)``, kept until ``budget_bytes`` are held."""

    def __init__(self, budget_bytes: int):
        self.budget_bytes = int(budget_bytes)
        self.frames: dict[tuple[int, int], tuple] = {}
        self.bytes = 0

    def get(self, key: tuple[int, int]) -> Optional[tuple]:
        return self.frames.get(key)

    def put(self, key: tuple[int, int], image: torch.Tensor, depth: torch.Tensor, lumen: torch.Tensor,
            has_depth: bool) -> None:
        size = image.nbytes + depth.nbytes + lumen.numel()  # lumen kept as int8
        if self.bytes + size <= self.budget_bytes:
            self.frames[key] = (image, depth, lumen.to(torch.int8), has_depth)
            self.bytes += size


def _flip_seed(seed: int, epoch: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, index]).generate_state(1)[0])


# ---------------------------------------------------------------------------------------------
# the dataset


class PairDataset(Dataset):
    """(target, source) pairs of one split; see the module docstring for pairing, splits and flips.

    Args:
        data_cfg: :class:`softennet.config.DataConfig`.
        split: ``"train"``, ``"val"`` or ``"test"``.
        seed: run seed for the flip draws (the training loop passes ``config.seed``).
        sequences / layout / manifest: already-read data (``build_datasets`` reads once for all splits).
    """

    def __init__(self, data_cfg, split: str, *, seed: int = 0, sequences: Optional[list[R.Sequence]] = None,
                 layout: Optional[str] = None, manifest: Optional[dict] = None):
        if split not in SPLITS:
            raise UserError(f"split: expected one of {', '.join(SPLITS)}, got {split!r}")
        self.cfg = data_cfg
        self.split = split
        self.seed = int(seed)
        self.epoch = 0
        self.size = (int(data_cfg.height), int(data_cfg.width))
        if sequences is None:
            sequences, layout, manifest, _ = load_sequences(data_cfg)
        layout = layout or data_cfg.dataset
        self.layout = layout
        models = {s.model for s in sequences}
        if len(models) > 1:
            raise DataError(f"data: sequences mix camera models {sorted(models)}; one model per dataset")
        self.camera_model = models.pop() if models else "pinhole"
        self.sequences = split_sequences(sequences, data_cfg, layout, manifest)[split]
        items = pair_items(self.sequences, split, data_cfg.frame_step)
        cap = data_cfg.max_train_pairs if split == "train" else data_cfg.max_eval_frames
        self.items = [items[i] for i in evenly_spaced(len(items), cap)]
        if split == "train" and not self.items:
            if not self.sequences:
                raise DataError(f"data: the train split has no pairs: val and test hold all of "
                                f"{', '.join(s.name for s in sequences)} (by default the last sequence is test); "
                                "set data.test_sequences: [] and data.val_sequences: [] to train on every "
                                "sequence, e.g. of a single video")
            names = ", ".join(s.name for s in self.sequences)
            raise DataError(f"data: the train split has no pairs (sequences: {names}); it needs sequences with "
                            f"runs of at least {2 * data_cfg.frame_step + 1} frames (data.frame_step = "
                            f"{data_cfg.frame_step})")
        self._flip_ok = [flip_allowed(s.model, s.cam, s.image_size[1]) for s in self.sequences]
        # data.train_labels = none: train and val items carry no ground truth (test keeps it)
        self.hide_truth = data_cfg.train_labels == "none" and split != "test"
        # data.lumen_labels: train and val lumen from another run's pseudo-labels (test keeps the truth)
        self.pseudo_lumen = data_cfg.lumen_labels is not None and split != "test"
        self._lumen_folder: Optional[Path] = None
        self.frame_cache = FrameCache(int(data_cfg.frame_cache_mb) * 2**20)

    # -- bookkeeping ------------------------------------------------------------------------
    @property
    def lumen_folder(self) -> Optional[Path]:
        """The pseudo-label folder this split's lumen labels come from (None: the dataset's own),
        checked complete on first use (so a dataset whose labels are not needed, e.g. for a look at
        the test split, never needs them)."""
        if self.pseudo_lumen and self._lumen_folder is None:
            lumen_cfg = self.cfg.lumen_labels
            folder = L.labels_folder(L.source_run_dir(lumen_cfg), lumen_cfg)
            L.read_labels_manifest(folder)
            self._lumen_folder = folder
        return self._lumen_folder

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Select the source side and flip draws of ``epoch`` (0-based)."""
        self.epoch = int(epoch)

    def pair(self, index: int) -> tuple[R.Sequence, int, int]:
        """(sequence, target position, source position) of item ``index`` in the current epoch."""
        si, t, srcs = self.items[index]
        s = srcs[0] if len(srcs) == 1 else srcs[(index + self.epoch) % 2]
        return self.sequences[si], t, s

    def will_flip(self, index: int) -> bool:
        """Whether item ``index`` is mirrored in the current epoch."""
        if not (self.cfg.hflip and self.split == "train" and self._flip_ok[self.items[index][0]]):
            return False
        gen = torch.Generator().manual_seed(_flip_seed(self.seed, self.epoch, index))
        return bool(torch.rand(1, generator=gen).item() < 0.5)

    def target_frame(self, index: int) -> tuple[str, int]:
        """(sequence name, frame index) of item ``index``'s target: the index from the frame's file
        name (``Sequence.frame_ids``), not its position in the sequence or in this dataset. A target
        appears once per split, so the pair names one frame of the split."""
        si, t, _ = self.items[index]
        seq = self.sequences[si]
        if len(seq.frame_ids) != len(seq.frames):
            raise DataError(f"sequence {seq.name}: {len(seq.frame_ids)} frame indices for "
                            f"{len(seq.frames)} frames; its reader must give each frame's index")
        return seq.name, int(seq.frame_ids[t])

    def describe(self, index: int) -> str:
        seq, t, s = self.pair(index)
        return f"{seq.name} frame {seq.frame_ids[t]} <- {seq.frame_ids[s]}"

    # -- loading ----------------------------------------------------------------------------
    def preload(self) -> None:
        """Decode every frame the items use into the cache now (within its budget), e.g. before
        DataLoader workers fork, so that they share it instead of each decoding its own."""
        for si, t, srcs in self.items:
            for pos in (t, *srcs):
                self._cached_frame(si, pos)

    def _cached_frame(self, si: int, pos: int):
        """Frame ``pos`` of sequence ``si`` (see :meth:`_frame`), from the cache when it is there."""
        hit = self.frame_cache.get((si, pos))
        if hit is None:
            hit = self._frame(self.sequences[si], pos)
            self.frame_cache.put((si, pos), *hit)
        img, depth, lumen, has = hit
        return img.clone(), depth.clone(), lumen.to(torch.int64, copy=True), has

    def _frame(self, seq: R.Sequence, pos: int):
        img = torch.from_numpy(R.load_frame(seq, pos)).permute(2, 0, 1).contiguous()
        img = resize_image(img, self.size)
        d = None if self.hide_truth else R.load_depth(seq, pos)
        if d is None:
            depth = torch.zeros(1, *self.size)
            lumen = torch.full(self.size, -1, dtype=torch.int64)
        else:
            depth = resize_nearest(torch.from_numpy(d)[None], self.size)
            lumen = lumen_from_depth(depth[0])
        if self.pseudo_lumen:
            mask = torch.from_numpy(L.load_mask(self.lumen_folder, seq.name, seq.frames[pos]))
            lumen = resize_nearest(mask[None].float(), self.size)[0].to(torch.int64)
        return img, depth, lumen, d is not None

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.items):
            raise IndexError(f"index {index} out of range for {len(self.items)} {self.split} pairs")
        seq, t, s = self.pair(index)
        si = self.items[index][0]
        img_t, depth_t, lumen_t, has_dt = self._cached_frame(si, t)
        img_s, depth_s, lumen_s, has_ds = self._cached_frame(si, s)
        H0, W0 = seq.image_size
        cam = scale_cam(torch.as_tensor(seq.cam, dtype=torch.float64), self.size[1] / W0, self.size[0] / H0)
        has_pose = seq.poses is not None and not self.hide_truth
        if has_pose:
            P = torch.as_tensor(seq.poses[[t, s]], dtype=torch.float64)
            T = invert_pose(P[1:2]) @ P[0:1]
            T = T[0]
        else:
            T = torch.eye(4, dtype=torch.float64)
        if self.will_flip(index):
            img_t, img_s, depth_t, depth_s = (x.flip(-1) for x in (img_t, img_s, depth_t, depth_s))
            lumen_t, lumen_s = lumen_t.flip(-1), lumen_s.flip(-1)
            cam = cam.clone()
            cam[2] = (self.size[1] - 1) - cam[2]
            T = _FLIP.to(T) @ T @ _FLIP.to(T)
        return {
            "target": img_t.float(), "source": img_s.float(),
            "depth_target": depth_t.float(), "depth_source": depth_s.float(),
            "has_depth": torch.tensor(has_dt and has_ds),
            "lumen_target": lumen_t, "lumen_source": lumen_s,
            "cam": cam.float(), "T_t2s": T.float(), "has_pose": torch.tensor(has_pose),
            "index": index, "source_after": torch.tensor(s > t),
        }


def video_cache_root(data_cfg) -> Path:
    """Where ``frames`` videos are decoded: ``<default_cache_root(data_cfg)>/video``."""
    return default_cache_root(data_cfg) / "video"


def load_sequences(data_cfg, progress: Optional[ProgressFn] = None):
    """(sequences, layout, manifest or None, root) for ``data_cfg``: one read serves all splits;
    ``progress`` receives the ``decode`` events of ``frames`` videos decoded on first use."""
    root = resolve_root(data_cfg)
    layout = data_cfg.dataset
    entry = DATASETS.get(layout, "data.dataset")
    if entry.fact("user_camera"):  # the reader takes the configuration's camera and frame range
        camera = (data_cfg.camera.model, data_cfg.camera.vector()) if data_cfg.camera is not None else None
        seqs = entry.load()(root, camera=camera, frame_range=data_cfg.frame_range,
                            cache_root=video_cache_root(data_cfg), progress=progress)
    else:
        seqs = entry.load()(root)
    manifest = R.read_manifest(root) if (Path(root) / "manifest.json").is_file() else None
    return seqs, layout, manifest, root


def build_datasets(data_cfg, seed: int = 0, progress: Optional[ProgressFn] = None) -> dict[str, PairDataset]:
    """``{"train", "val", "test"}`` datasets from one read of the data folder (val/test may be empty);
    ``progress`` as :func:`load_sequences`."""
    seqs, layout, manifest, _ = load_sequences(data_cfg, progress)
    return {split: PairDataset(data_cfg, split, seed=seed, sequences=seqs, layout=layout, manifest=manifest)
            for split in SPLITS}
