"""Check the data of the runs about to train, once per distinct source, before any worker starts.

``sweep run`` (and ``softennet reproduce``) call :func:`preflight`: every variant's data folder must
be set; then each distinct data source of the runs to train is read once, as training would read
it: the folder exists (or, for ``frames``, is a video file), holds the layout its ``data.dataset``
names, its sequences and frames are found (a phantom is rendered into its cache, a video decoded
into the frame cache: work the first run would do anyway, done once), and each split the runs use
is non-empty (train has pairs; test has frames unless ``data.test_sequences: []`` asks for none).
All problems are raised together in one :class:`~softennet.errors.UserError`, each naming the
source and the variants that use it, and nothing is launched.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from softennet.data import readers, video
from softennet.errors import DataError, UserError
from softennet.registry import DATASETS
from softennet.sweep.spec import unique_variants

SOURCE_KEYS = ("dataset", "root", "cache_dir", "frame_range", "camera")
SPLIT_KEYS = ("val_sequences", "test_sequences", "frame_step", "max_train_pairs", "max_eval_frames",
              "train_labels")


@dataclass
class SourceCheck:
    """One data source as read: ``splits`` counts the pairs (train) and frames (val, test)."""

    description: str
    variants: list[str]
    sequences: int = 0
    frames: int = 0
    splits: dict = field(default_factory=dict)

    def line(self) -> str:
        counts = ", ".join(f"{k} {v}" for k, v in self.splits.items())
        return (f"data {self.description}: {self.sequences} sequences, {self.frames} frames ({counts}); "
                f"{len(self.variants)} runs")


def _pick(data_cfg, keys) -> str:
    d = data_cfg.model_dump(mode="json")
    blob = {k: d.get(k) for k in keys}
    if "root" in keys and data_cfg.root is None:
        blob["phantom"] = d.get("phantom")
    return json.dumps(blob, sort_keys=True, default=str)


def readable_layouts(dataset: str) -> tuple[str, ...]:
    """The detected layouts a configured ``dataset`` reads: its own and its registered ``readable``
    ones (SimCol3D reads the phantom, which is SimCol3D plus a manifest)."""
    return (dataset, *DATASETS.get(dataset, "data.dataset").fact("readable"))


def describe_source(data_cfg) -> str:
    """``data.root /x (ucl2019)`` or ``phantom (seed 0, 3 x 12 frames, 32 px, pinhole)``."""
    if data_cfg.root is None:
        p = data_cfg.phantom
        return f"phantom (seed {p.seed}, {p.sequences} x {p.frames} frames, {p.size} px, {p.camera})"
    return f"data.root {data_cfg.root} ({data_cfg.dataset})"


def _check_layout(data_cfg) -> None:
    """The root exists and holds a layout its dataset reads (a ``frames`` root may be a video)."""
    if data_cfg.root is None:
        return
    root = Path(data_cfg.root).expanduser()
    takes_video = DATASETS.get(data_cfg.dataset).fact("takes_video")
    if takes_video and video.is_video(root):
        return
    if not root.exists():
        raise DataError("data folder does not exist")
    if not root.is_dir():
        raise DataError(f"not a folder{' or a video file' if takes_video else ''}")
    layout = readers.detect_layout(root)
    if layout not in readable_layouts(data_cfg.dataset):
        raise DataError(f"holds the {layout} layout, but data.dataset is {data_cfg.dataset}")


def _split_counts(data_cfg, loaded) -> dict:
    """Pairs / frames per split for one data configuration, from already-read sequences."""
    from softennet.data.pairs import SPLITS, PairDataset
    seqs, layout, manifest, _ = loaded
    counts = {}
    for split in SPLITS:  # the train split raises when it has no pairs
        counts[split] = len(PairDataset(data_cfg, split, sequences=seqs, layout=layout, manifest=manifest))
    if not counts["test"] and data_cfg.test_sequences != []:
        raise DataError("the test split is empty (set data.test_sequences: [] to train without one)")
    return counts


def check_source(variants: list, names: list[str]) -> SourceCheck:
    """Read the one data source of ``variants`` (their data configs differ in split keys at most)."""
    from softennet.data.pairs import load_sequences

    first = variants[0].config.data
    _check_layout(first)
    loaded = load_sequences(first)
    seqs = loaded[0]
    check = SourceCheck(describe_source(first), names, sequences=len(seqs), frames=sum(len(s) for s in seqs))
    by_split: dict[str, dict] = {}
    for v in variants:
        key = _pick(v.config.data, SPLIT_KEYS)
        if key not in by_split:
            by_split[key] = _split_counts(v.config.data, loaded)
    check.splits = next(iter(by_split.values()))
    return check


def check_data(variants: list, log: Optional[Callable[[str], None]] = None) -> list[SourceCheck]:
    """Read each distinct data source of ``variants`` once (see the module docstring); one
    :class:`UserError` listing every source that fails, with the variants using it."""
    groups: dict[str, list] = {}
    for v in variants:
        groups.setdefault(_pick(v.config.data, SOURCE_KEYS), []).append(v)
    checks, problems = [], []
    for members in groups.values():
        names = [f"{v.sweep}:{v.label}" for v in members]
        try:
            check = check_source(members, names)
        except (UserError, OSError) as exc:
            used = ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")
            data = members[0].config.data
            message = str(exc)
            for prefix in {f"{data.root}: ", f"{Path(data.root or '.').expanduser()}: "}:
                message = message[len(prefix):] if message.startswith(prefix) else message  # named already
            problems.append(f"{describe_source(data)}: {message}\n  used by: {used}")
            continue
        checks.append(check)
        if log is not None:
            log(check.line())
    if problems:
        raise UserError("data check failed, nothing was launched:\n" + "\n".join(problems))
    return checks


def _unset_roots(specs) -> list[str]:
    problems = []
    for spec in specs:
        for v in spec.variants:
            data = v.config.data
            if data.root is None and not DATASETS.get(data.dataset).fact("renders"):
                env = [var for key, var in spec.unset_env if key.endswith("data.root")]
                hint = f"set {env[0]} or pass --data-root" if env else "set data.root or pass --data-root"
                problems.append(f"{spec.path}: {v.label}: data.root: not set for dataset {data.dataset} ({hint})")
    return list(dict.fromkeys(problems))


def preflight(specs, variants: Optional[list] = None, log: Optional[Callable[[str], None]] = None) -> list[SourceCheck]:
    """Refuse to start (a :class:`UserError`, nothing launched) when a variant's data folder is
    unset, or when a data source of ``variants`` (default: every variant of ``specs``) cannot be
    read as training would read it."""
    unset = _unset_roots(specs)
    if unset:
        raise UserError("\n".join(unset[:10]) + (f"\n... and {len(unset) - 10} more" if len(unset) > 10 else ""))
    if variants is None:
        variants = unique_variants(specs)
    return check_data(variants, log)
