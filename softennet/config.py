"""Typed, validated configuration for one training run, and its presets.

A configuration is plain data (YAML or dict) validated into :class:`Config`. Unknown keys and wrong
types raise :class:`ConfigError` naming the dotted key path and the expected type. Presets live in
``softennet/presets/<name>.yaml``; a YAML file may ``extends:`` a preset or another file.

The run id of a configuration is :func:`config_hash` over :func:`result_dict`, which drops the keys
that cannot change the result (:data:`NON_RESULT_KEYS`).
"""
from __future__ import annotations

import copy
import hashlib
import json
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from softennet.errors import UserError
from softennet.metric_registry import DEFAULT_METRIC, DIRECTIONS, METRICS, default_metric, get_metric, resolve_mode
from softennet.registry import CAMERAS, DATASETS, NO_PATHWAY, pathway_kinds

PRESET_DIR = Path(__file__).with_name("presets")
# names of softennet.registry's extension points, checked against the registry when validated
DatasetName = Annotated[str, AfterValidator(DATASETS.validator("data.dataset"))]
CameraModel = Annotated[str, AfterValidator(CAMERAS.validator("camera"))]


def _pathway_kind(name: str) -> str:
    if name not in pathway_kinds():
        raise ValueError(f"unknown pathway kind {name!r}: expected one of {', '.join(pathway_kinds())}")
    return name


PathwayKind = Annotated[str, AfterValidator(_pathway_kind)]
RankingMode = Literal[DIRECTIONS]  # "min" | "max", softennet.metric_registry.DIRECTIONS


class ConfigError(UserError, ValueError):
    """A configuration that cannot be used; the message names the source, key path and expectation."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class PhantomConfig(_Strict):
    """Rendering parameters of the embedded phantom (used when ``data.dataset == 'phantom'``)."""

    seed: int = 0
    sequences: int = 9  # one per material x lighting by default (3 x 3)
    frames: int = 60
    size: int = 64
    camera: CameraModel = "pinhole"
    fov_deg: float = 90.0
    xi: float = 0.4  # double-sphere parameters, used only with camera == double_sphere
    ds_alpha: float = 0.55
    # principal point shift as fractions of the image width and height: cx = (W-1)/2 + dx * W, cy likewise
    principal_offset: tuple[float, float] = (0.0, 0.0)


class CameraConfig(_Strict):
    """Intrinsics of a ``frames`` data set, in pixels of the stored frames (pixel centres at integers).

    Scaled to ``data.height`` x ``data.width`` like every dataset's camera. With a ``cam.txt`` beside
    the frames as well, both must give the same fx, fy, cx, cy (the model and xi, alpha come from here).
    """

    model: CameraModel = "pinhole"
    fx: float
    fy: float
    cx: float
    cy: float
    xi: Optional[float] = None  # double sphere only
    alpha: Optional[float] = None

    @model_validator(mode="after")
    def _check(self) -> "CameraConfig":
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"fx, fy: focal lengths must be positive, got {self.fx}, {self.fy}")
        params = CAMERAS.get(self.model).fact("params")
        if params:
            if self.xi is None or self.alpha is None:
                raise ValueError(f"xi, alpha: required for model {self.model}")
            if not -1.0 < self.xi < 1.0 or not 0.0 <= self.alpha < 1.0:
                raise ValueError(f"xi, alpha: need -1 < xi < 1 and 0 <= alpha < 1, got {self.xi}, {self.alpha}")
        elif self.xi or self.alpha:
            users = ", ".join(e.name for e in CAMERAS if e.fact("params"))
            raise ValueError(f"xi, alpha: only for model {users} (a {self.model} camera has none)")
        return self

    def vector(self) -> list[float]:
        """``[fx, fy, cx, cy, xi, alpha]`` (xi = alpha = 0 for a pinhole)."""
        return [self.fx, self.fy, self.cx, self.cy, self.xi or 0.0, self.alpha or 0.0]


PSEUDO_RULES = ("depth_percentile",)  # how a dependency's predictions become lumen labels


class LumenLabelsConfig(_Strict):
    """Lumen labels from another run's predictions (``data.lumen_labels``; docs/method.md#pseudo-labels).

    ``from`` names the run whose depth predictions give the labels: in a sweep, the label of another
    variant of the same sweep (resolved to that variant's run id, ``run``, when the sweep is
    expanded); for ``softennet train``, a run directory. ``rule: depth_percentile``: a pixel is lumen
    where the predicted depth is at or beyond the frame's ``percentile``-th percentile, the rule the
    data sets' own labels follow (:func:`softennet.data.pairs.lumen_from_depth`). ``checkpoint``: which
    of that run's checkpoints predicts. The run id hashes ``run``, ``rule``, ``percentile`` and
    ``checkpoint``; ``from`` (a name) and ``run_dir`` (where the run is) are not part of it.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, populate_by_name=True)

    from_: str = Field(alias="from", min_length=1)
    rule: Literal["depth_percentile"] = "depth_percentile"
    percentile: float = 95.0
    checkpoint: Literal["best", "last"] = "best"
    run: Optional[str] = None  # the dependency's run id (filled in by the sweep's expansion)
    run_dir: Optional[str] = None  # the dependency's run directory (filled in where the run is trained)

    @field_validator("percentile")
    @classmethod
    def _percentile(cls, v: float) -> float:
        if not 0 < v < 100:
            raise ValueError(f"must be in (0, 100), got {v}")
        return v


class DataConfig(_Strict):
    dataset: DatasetName = "phantom"  # a name of softennet.registry.DATASETS
    root: Optional[str] = None  # data folder; for the phantom: None renders into the cache
    # cache root of rendered phantoms and, under video/, decoded video frames
    # (default: $SOFTENNET_CACHE or ~/.cache/softennet/phantom)
    cache_dir: Optional[str] = None
    phantom: PhantomConfig = Field(default_factory=PhantomConfig)
    height: int = 64
    width: int = 64
    hflip: bool = True  # applied only to centred pinhole data
    frame_step: int = 1  # source = target +/- frame_step
    # explicit split by sequence name; None uses the dataset's own split (UCL 2019: docs/method.md#ucl-2019;
    # phantom/SimCol3D: last sequences held out)
    val_sequences: Optional[list[str]] = None
    test_sequences: Optional[list[str]] = None
    max_train_pairs: Optional[int] = None  # cap (deterministic subset) for CPU-sized runs
    max_eval_frames: Optional[int] = None
    num_workers: int = 0
    # decoded frames kept in memory per split (MiB; 0: decode every item from its files)
    frame_cache_mb: int = Field(default=1024, ge=0)
    # frames only: [start, stop) frame indices of each sequence (a video's decoded frame index; an image
    # folder's position in natural order); stop null = to the end
    frame_range: Optional[tuple[int, Optional[int]]] = None
    camera: Optional[CameraConfig] = None  # frames only: intrinsics, when no cam.txt gives them
    # "none" hides the ground truth from training: train and val items carry no depth, lumen or pose
    # (as a user's video); the test split keeps it for evaluation
    train_labels: Literal["dataset", "none"] = "dataset"
    # train and val lumen labels from another run's depth predictions (default: the dataset's own)
    lumen_labels: Optional[LumenLabelsConfig] = None

    @field_validator("height", "width")
    @classmethod
    def _multiple_of_32(cls, v: int) -> int:
        if v <= 0 or v % 32:
            raise ValueError(f"must be a positive multiple of 32, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> "DataConfig":
        if not DATASETS.get(self.dataset).fact("user_camera"):
            for key in ("frame_range", "camera"):
                if getattr(self, key) is not None:
                    users = ", ".join(DATASETS.with_fact("user_camera"))
                    raise ValueError(f"{key}: only for dataset {users} "
                                     f"({self.dataset} brings its own frames and camera)")
        if self.frame_range is not None:
            start, stop = self.frame_range
            if start < 0 or (stop is not None and stop <= start):
                raise ValueError(f"frame_range: need [start, stop) with 0 <= start < stop, got {list(self.frame_range)}")
        return self


class ModelConfig(_Strict):
    tasks: list[Literal["depth", "lumen"]] = Field(default_factory=lambda: ["depth", "lumen"])
    pathway: PathwayKind = "pac"  # NO_PATHWAY or a name of softennet.registry.PATHWAYS
    pathway_levels: list[int] = Field(default_factory=lambda: [0, 1, 2, 3, 4])  # decoder levels, 4 = coarsest
    pathway_directions: list[Literal["lumen_to_depth", "depth_to_lumen"]] = Field(
        default_factory=lambda: ["lumen_to_depth", "depth_to_lumen"])
    encoder_layers: Literal[18] = 18
    pretrained: Optional[str] = None  # local ImageNet ResNet18 state_dict file
    min_depth: float = 0.1
    max_depth: float = 20.0
    # the pose decoder's output factor (Monodepth2: 0.01); translation is in the depth's units (cm)
    pose_scale: float = 0.01
    # the order the pose decoder reads a pair in. "temporal" (Monodepth2): always (earlier, later), and the
    # pose is inverted when the source is the earlier frame, so the network predicts the forward motion in
    # every pair. "pair": (target, source) as given, so it must also tell from the images which way the
    # camera moved (a sign flip between the two halves of the pairs)
    pose_order: Literal["temporal", "pair"] = "temporal"

    @model_validator(mode="after")
    def _check(self) -> "ModelConfig":
        if not self.tasks:
            raise ValueError("tasks: at least one of depth, lumen")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks: duplicates in {self.tasks}")
        if self.pathway != NO_PATHWAY and set(self.tasks) != {"depth", "lumen"}:
            raise ValueError(f"pathway: pathways need both tasks (set pathway: {NO_PATHWAY} for a baseline)")
        bad = [lvl for lvl in self.pathway_levels if lvl not in range(5)]
        if bad:
            raise ValueError(f"pathway_levels: levels must be in 0..4, got {bad}")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError("min_depth/max_depth: need 0 < min_depth < max_depth")
        if not self.pose_scale > 0:
            raise ValueError(f"pose_scale: need a positive factor, got {self.pose_scale}")
        return self


class LossConfig(_Strict):
    eta: float = 0.85
    sigma: tuple[float, float, float] = (1.0, 0.5, 0.001)  # photometric, consistency, smoothness
    # SSIM window of the photometric loss: "box" (SfMLearner / Monodepth2: a mean over ssim_window x
    # ssim_window pixels) or "gaussian" (kornia's, sigma 1.5); docs/method.md#photometric-loss
    ssim: Literal["box", "gaussian"] = "box"
    ssim_window: int = 3
    scales: int = 4
    validity_mask: bool = True
    ego_mask: bool = True
    clip: bool = True
    clip_percentile: float = 95.0
    consistency: bool = True
    occlusion_weight: bool = True
    smoothness: bool = True
    weighting: Literal["fixed", "learned"] = "learned"
    w_depth: float = 1.0
    w_lumen: float = 1.0
    rho_clamp: float = 3.0

    @field_validator("clip_percentile")
    @classmethod
    def _pct(cls, v: float) -> float:
        if not 0 < v <= 100:
            raise ValueError(f"must be in (0, 100], got {v}")
        return v

    @field_validator("ssim_window")
    @classmethod
    def _ssim_window(cls, v: int) -> int:
        if v < 1 or v % 2 == 0:
            raise ValueError(f"must be a positive odd integer, got {v}")
        return v

    @field_validator("scales")
    @classmethod
    def _scales(cls, v: int) -> int:
        if v not in range(1, 5):
            raise ValueError(f"must be 1..4, got {v}")
        return v


class AlphaConfig(_Strict):
    """PAC-alpha schedule. ``fixed``: ``value``; ``geometric``: start * factor**(epoch // period), capped;
    ``list``: ``values[epoch]`` (last value repeated)."""

    mode: Literal["fixed", "geometric", "list"] = "geometric"
    value: float = 1.0
    start: float = 1e-4
    factor: float = 2.0
    period_epochs: int = 5
    cap: float = 1.0
    values: list[float] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> "AlphaConfig":
        if self.mode == "list" and not self.values:
            raise ValueError("values: mode 'list' needs a non-empty list")
        if self.period_epochs < 1:
            raise ValueError("period_epochs: must be >= 1")
        return self

    def at(self, epoch: int) -> float:
        """Alpha in effect during ``epoch`` (0-based)."""
        if self.mode == "fixed":
            return float(self.value)
        if self.mode == "list":
            return float(self.values[min(epoch, len(self.values) - 1)])
        return float(min(self.cap, self.start * self.factor ** (epoch // self.period_epochs)))


class OptimConfig(_Strict):
    lr: float = 1e-4
    lr_milestones: list[int] = Field(default_factory=lambda: [30])  # epochs after which lr *= lr_gamma
    lr_gamma: float = 0.5
    weight_decay: float = 0.0


class TrainConfig(_Strict):
    epochs: int = 40
    batch_size: int = 20
    max_steps_per_epoch: Optional[int] = None
    eval_every_epochs: int = 1
    checkpoint_every_steps: int = 200
    log_every_steps: int = 10
    # the networks' autocast dtype (softennet/precision.py): fp32 | bf16 | fp16 (CUDA only, with a
    # gradient scaler) | auto (bf16 where the CPU or GPU has it natively, else fp16 on CUDA, else fp32).
    # Part of the run id; the resolved choice is recorded in env.json
    precision: Literal["fp32", "bf16", "fp16", "auto"] = "auto"
    # torch.compile of the networks and the losses (softennet/training/compile.py): on | off | auto (where
    # measured faster: nowhere yet, so eager). auto is not part of the run id
    # (float rounding only; env.json records the choice); an explicit on / off is (LEFT_OUT_AT)
    compile: Literal["auto", "on", "off"] = "auto"

    @field_validator("compile", mode="before")
    @classmethod
    def _yaml_switch(cls, value: Any) -> Any:
        # YAML 1.1 (PyYAML) reads a bare on / off as true / false
        return {True: "on", False: "off"}.get(value, value) if isinstance(value, bool) else value

    @model_validator(mode="before")
    @classmethod
    def _removed_amp(cls, data: Any) -> Any:
        if isinstance(data, dict) and "amp" in data:
            raise ValueError("amp: removed; use train.precision: fp32 | bf16 | fp16 | auto (amp: true was "
                             "float16 autocast on CUDA only: precision fp16 on CUDA; amp: false: precision fp32)")
        return data


LAST_CHECKPOINT = "last"  # eval.best_metric: keep the latest evaluation's checkpoint


class EvalConfig(_Strict):
    val_split: Literal["val", "test"] = "val"
    # which validation metric picks checkpoints/best.pt (a name of softennet.metric_registry), or
    # "last": the checkpoint of the latest evaluation (no selection; at small budgets validation noise
    # otherwise picks an early epoch, before a two-task run's second head has learned)
    best_metric: str = DEFAULT_METRIC
    # min or max; unset: the metric's direction ("min" with best_metric "last", where it is unused)
    best_mode: Optional[RankingMode] = None
    batch_size: int = 8

    @field_validator("best_metric")
    @classmethod
    def _known_metric(cls, name: str) -> str:
        if name != LAST_CHECKPOINT:
            get_metric(name, also=(LAST_CHECKPOINT,))
        return name

    @model_validator(mode="after")
    def _resolve_mode(self) -> "EvalConfig":
        if self.best_mode is None and self.best_metric == LAST_CHECKPOINT:
            object.__setattr__(self, "best_mode", "min")  # unused; "min" keeps the run ids of such configs
        elif self.best_mode is None:
            object.__setattr__(self, "best_mode", resolve_mode(self.best_metric, where="best_metric",
                                                               mode_key="best_mode"))
        return self


class LoggingConfig(_Strict):
    """What a run writes for people to watch (never part of its id): TensorBoard event files under
    ``<run_dir>/tb/`` (losses, task weights, alpha, lr, pairs/s, validation metrics and frames)."""

    tensorboard: bool = True


class Config(_Strict):
    data: DataConfig = Field(default_factory=DataConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    alpha: AlphaConfig = Field(default_factory=AlphaConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: Optional[int] = None  # torch CPU threads; None leaves torch's default

    @model_validator(mode="after")
    def _check(self) -> "Config":
        metric = METRICS.get(self.eval.best_metric)
        if self.data.lumen_labels is not None and "lumen" not in self.model.tasks:
            raise ValueError("data.lumen_labels: the model has no lumen task to train on them")
        if metric is not None and metric.task not in self.model.tasks:
            # e.g. a lumen-only baseline cannot be ranked on a depth metric: rank on lumen IoU
            fallback = default_metric(self.model.tasks)
            object.__setattr__(self.eval, "best_metric", fallback)
            object.__setattr__(self.eval, "best_mode", resolve_mode(fallback))
        return self


# Keys that cannot change a run's numbers: excluded from its id.
NON_RESULT_KEYS = (
    "data.root",
    "data.cache_dir",
    "data.num_workers",
    "data.frame_cache_mb",
    "device",
    "threads",
    "train.log_every_steps",
    "train.checkpoint_every_steps",
    "eval.batch_size",
    "logging",
    "data.lumen_labels.from",
    "data.lumen_labels.run_dir",
)
# Keys left out of the id while unset, so configurations from before they existed keep their ids.
OPTIONAL_RESULT_KEYS = ("data.lumen_labels",)
# Keys left out of the id at this value: train.compile auto (the machine decides, as for the thread
# count; env.json records the choice). An explicit on / off pins it and is in the id, so that compiled
# and eager runs of one configuration are two runs that a sweep can compare (sweeps/phantom/compile.yaml).
LEFT_OUT_AT = {"train.compile": "auto"}


# ---------------------------------------------------------------------------------------------
# loading


def _format_loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc)


def _expected(err: dict) -> str:
    kind = err.get("type", "")
    if kind == "extra_forbidden":
        return "unknown key"
    return err.get("msg", kind).removeprefix("Value error, ")  # pydantic's prefix of a validator's own message


def validate(data: dict, source: str = "<config>") -> Config:
    """Validate a plain dict into a :class:`Config`; errors name ``source`` and the key path."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            path = _format_loc(err["loc"]) or "<root>"
            got = err.get("input")
            got_s = "" if isinstance(got, dict) else f" (got {got!r})"
            lines.append(f"{source}: {path}: {_expected(err)}{got_s}")
        raise ConfigError("\n".join(lines)) from None


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: file does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_raw(source: Union[str, Path, dict], _seen: Optional[tuple] = None, _base_dir: Optional[Path] = None) -> dict:
    """Resolve a preset name, YAML file or dict (following ``extends``) into a plain, unvalidated dict."""
    _seen = _seen or ()
    if isinstance(source, dict):
        data = copy.deepcopy(source)
        here = _base_dir or Path.cwd()
        name = "<inline>"
    else:
        text = str(source)
        path = Path(text)
        if not text.endswith((".yaml", ".yml")) and not path.exists():
            if text not in preset_names():
                raise ConfigError(f"{text}: neither a preset ({', '.join(preset_names())}) nor an existing file")
            path = PRESET_DIR / f"{text}.yaml"
        elif _base_dir is not None and not path.is_absolute():
            path = _base_dir / path
        path = path.resolve()
        if path in _seen:
            chain = " -> ".join(str(p) for p in (*_seen, path))
            raise ConfigError(f"{path}: extends cycle: {chain}")
        _seen = (*_seen, path)
        data = _read_yaml(path)
        here = path.parent
        name = str(path)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{name}: extends: expected a preset name or file path, got {parent!r}")
    base = load_raw(parent, _seen, here)
    return deep_merge(base, data)


def deep_merge(base: dict, update: dict) -> dict:
    """Recursively merge ``update`` into a copy of ``base`` (mappings merge, everything else replaces)."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def apply_overrides(data: dict, overrides: Optional[dict[str, Any]], source: str = "<overrides>") -> dict:
    """Return a copy of ``data`` with dotted-key overrides applied: ``{"model.pathway": "conv"}``."""
    out = copy.deepcopy(data)
    for dotted, value in (overrides or {}).items():
        parts = dotted.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"{source}: {'.'.join(parts[:i + 1])}: is not a mapping, cannot set {dotted}")
            node = nxt
        node[parts[-1]] = copy.deepcopy(value)
    return out


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """Nested mappings as dotted keys (the inverse of :func:`apply_overrides`): ``{"a": {"b": 1}}`` ->
    ``{"a.b": 1}``; an empty mapping stays a value."""
    out = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, dotted + "."))
        else:
            out[dotted] = value
    return out
def config_diff(base: "Config", cfg: "Config") -> dict[str, Any]:
    """Dotted keys whose resolved value in ``cfg`` differs from ``base`` (``cfg``'s values; a
    section unset in ``base`` and set in ``cfg`` gives its keys, not the section's ``None``)."""
    a, b = flatten(to_dict(base)), flatten(to_dict(cfg))
    return {k: b[k] for k in sorted(b) if a.get(k, object()) != b[k]}


def _submodel(annotation) -> Optional[type]:
    """The pydantic model a field holds (also through ``Optional[...]``), or None for a value."""
    for candidate in (annotation, *typing.get_args(annotation)):
        if isinstance(candidate, type) and issubclass(candidate, BaseModel):
            return candidate
    return None


def check_key(dotted: str, source: str = "<overrides>") -> None:
    """Raise :class:`ConfigError` naming ``dotted`` when it is not a key of :class:`Config`
    (``train.epochs`` is; ``train.epoch`` and ``train.epochs.x`` are not)."""
    model, parts = Config, dotted.split(".")
    for i, part in enumerate(parts):
        known = model.model_fields
        if part not in known:
            where = ".".join(parts[:i]) or "the top level"
            raise ConfigError(f"{source}: {dotted}: unknown key {part!r} at {where}: expected one of "
                              f"{', '.join(known)}")
        if i == len(parts) - 1:
            return
        model = _submodel(known[part].annotation)
        if model is None:
            raise ConfigError(f"{source}: {dotted}: {'.'.join(parts[:i + 1])} is a value, not a mapping")


def load_config(source: Union[str, Path, dict, Config], overrides: Optional[dict[str, Any]] = None) -> Config:
    """Load and validate a configuration from a preset name, a YAML path or a dict, plus overrides."""
    if isinstance(source, Config):
        source = source.model_dump(mode="json")
    raw = load_raw(source)
    raw = apply_overrides(raw, overrides)
    name = source if isinstance(source, (str, Path)) else "<inline>"
    return validate(raw, str(name))


def to_dict(cfg: Config) -> dict:
    return cfg.model_dump(mode="json", by_alias=True)


def _pop_key(data: dict, dotted: str, only_none: bool = False, only: Any = None) -> None:
    """Remove ``dotted`` from nested ``data`` (nothing when a level is missing or unset; with
    ``only_none`` only when it is None, with ``only`` only when it equals that)."""
    node: Any = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.get(part) if isinstance(node, dict) else None
    if not (isinstance(node, dict) and parts[-1] in node):
        return
    value = node[parts[-1]]
    if (not only_none or value is None) and (only is None or value == only):
        del node[parts[-1]]


def result_dict(cfg: Union[Config, dict]) -> dict:
    """The resolved configuration minus :data:`NON_RESULT_KEYS`, the unset
    :data:`OPTIONAL_RESULT_KEYS` and :data:`LEFT_OUT_AT`'s keys at their value (what a run id hashes)."""
    data = to_dict(cfg) if isinstance(cfg, Config) else to_dict(validate(cfg))
    for dotted in NON_RESULT_KEYS:
        _pop_key(data, dotted)
    for dotted in OPTIONAL_RESULT_KEYS:
        _pop_key(data, dotted, only_none=True)
    for dotted, value in LEFT_OUT_AT.items():
        _pop_key(data, dotted, only=value)
    return data


def config_hash(cfg: Union[Config, dict], length: int = 12) -> str:
    """Content hash of the result-relevant configuration: same configuration, same id."""
    blob = json.dumps(result_dict(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)
