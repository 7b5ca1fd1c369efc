"""Sweep spec grammar (``sweeps/*.yaml``): validation and deterministic expansion into variants.

A sweep file::

    name: phantom-table1          # default: the file's stem; unique among the sweeps loaded together
    description: free text
    base: base.yaml               # preset name, YAML file (relative to this file) or an inline mapping
                                  # (an inline mapping may itself say ``extends: <preset or file>``)
    seeds: [0, 1]                 # sets config ``seed``; one run per seed and row (default: base seed)
    grid: {alpha.value: [1.0e-4, 1.0e-3]}          # cartesian product, applied to every variant
    zip: {loss.w_depth: [0.4, 0.6], loss.w_lumen: [0.6, 0.4]}   # paired lists, equal lengths
    variants:                     # the table rows, in order
      - label: softennet          # unique; may hold {key} placeholders when the variant has axes
        display: SoftEnNet        # name shown in tables (default: the label)
        paper_row: SoftEnNet      # the row of the reference table this reproduces
        overrides: {model.pathway: pac}   # dotted keys over the base
        grid: {...}               # per-variant axes (same rules as the top-level ones)
        zip: {...}
    select: {metric: abs_rel, mode: min}          # how the winner is picked
    report: {title: ..., caption: ..., columns: [rmse, a1], reference: table1}
    claims:                       # what the report tests (see docs/verdicts.md); one comparison per
      - name: PAC beats simple pathways   # better x than x metric
        better: softennet         # a variant label of this sweep (an expanded one, e.g. alpha=0.1), or a list
        than: simple_pathways     # a label or a list: one comparison each
        metrics: [abs_rel, lumen_iou]     # registry metrics with a direction, which both rows compute
        primary: abs_rel          # the metric the verdict is on (default: the first); the others are secondary
        margin: 0.01              # optional: the smallest difference of the primary metric that matters (> 0)
    resources: {num_cpus: 1, num_gpus: 0}         # per variant, for the ray executor
    retries: 1                    # extra attempts after a failure, per ``sweep run``
    store: ../runs                # run store folder, relative to this file (default: runs beside it)
    eval_on:                      # extra datasets every finished run is evaluated on (after sweep run)
      - {dataset: simcol3d, root: ${SIMCOL3D}, split: all}   # also sequences: [..], title: ..

A variant may take its lumen labels from another variant's depth predictions,
``data.lumen_labels: {from: LABEL, rule: depth_percentile, percentile: 95}``: it is trained after
that variant, and its id hashes that variant's id (``softennet/sweep/deps.py``).

String values anywhere (also in base files) may use ``${VAR}`` or ``${VAR:-default}``; an unset
variable without a default gives ``None`` and is listed in :attr:`SweepSpec.unset_env` (``sweep run``
refuses to start a variant whose data folder is unset).

Expansion order is deterministic: variants in file order; within a variant, zip rows (outer) times
the grid's cartesian product (keys in file order), top-level axes outermost; then seeds. A row's
overrides are applied as: top-level axes, then the variant's ``overrides``, then its own axes.
Auto labels: ``<label>/<short>=<value>,...`` (or just ``<short>=<value>`` without a label), where
``short`` is the key's last segment (``alpha.value`` -> ``alpha``; full key when two axes clash).

Claims are checked against the expanded rows: every label must be a row of this sweep, ``better``
and ``than`` must not share one, names are unique, and each metric must have a direction (from
the metric registry) and a task both rows have (no depth metric against the lumen baseline);
``primary`` must be one of the claim's metrics and ``margin`` a finite number > 0. Claims
change no run; they change what the report says, so they enter :func:`spec_hash` (as ``report`` does).

The command line adds :class:`SweepOptions`: ``--set KEY=VALUE`` overrides applied over every
variant (after its own overrides and axes, so ids change; the base is shown with them applied),
``--seeds`` replacing ``seeds:``, and ``--only`` keeping some labels.
"""
from __future__ import annotations

import fnmatch
import hashlib
import itertools
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from softennet.config import (Config, ConfigError, DatasetName, RankingMode, apply_overrides, check_key, config_diff,
                              config_hash, load_raw, validate)
from softennet.evaluation.eval_data import EvalTarget
from softennet.metric_registry import DEFAULT_METRIC, MetricError, check_name, get_metric, resolve_mode
from softennet.sweep.deps import resolve_dependencies
from softennet.sweep.errors import SweepError
from softennet.sweep.lease import DEFAULT_TIMEOUT_S
from softennet.sweep.store import RunStore

REFERENCE_TABLES = Path(__file__).resolve().parent.parent / "reference" / "paper_tables.yaml"
MetricName = Annotated[str, AfterValidator(check_name)]  # a name of softennet.metric_registry


# ---------------------------------------------------------------------------------------------
# the file's structure


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SelectSpec(_Strict):
    """How the winner of a sweep is picked: the best ``metric`` of the test metrics, ``min`` or ``max``
    (unset: the metric's direction)."""

    metric: MetricName = DEFAULT_METRIC
    mode: Optional[RankingMode] = None

    @model_validator(mode="after")
    def _resolve_mode(self) -> "SelectSpec":
        self.mode = resolve_mode(self.metric, self.mode, where="metric", mode_key="select.mode")
        return self


class ReportSpec(_Strict):
    """What the report engineer renders: title, caption, metric columns and the reference table."""

    title: Optional[str] = None
    caption: Optional[str] = None
    columns: Optional[list[MetricName]] = None
    reference: Optional[Literal["table1", "table2", "table3"]] = None


class ResourcesSpec(_Strict):
    """Per-variant resources for the ray executor."""

    num_cpus: float = Field(1.0, gt=0)
    num_gpus: float = Field(0.0, ge=0)


class EvalOnSpec(_Strict):
    """One extra dataset every finished run of the sweep is evaluated on (``softennet eval --data``);
    ``root`` None (an unset ``${VAR}``) skips it."""

    dataset: DatasetName  # a name of softennet.registry.DATASETS
    root: Optional[str] = None
    split: Literal["test", "val", "all"] = "test"
    sequences: Optional[list[str]] = None
    title: Optional[str] = None

    def target(self):
        """The :class:`softennet.evaluation.eval_data.EvalTarget` (needs ``root``)."""
        return EvalTarget(self.dataset, str(self.root), self.split,
                          tuple(self.sequences) if self.sequences is not None else None)


class VariantSpec(_Strict):
    label: Optional[str] = None
    display: Optional[str] = None
    paper_row: Optional[str] = None
    overrides: dict[str, Any] = Field(default_factory=dict)
    grid: Optional[dict[str, list[Any]]] = None
    zip: Optional[dict[str, list[Any]]] = None


class ClaimSpec(_Strict):
    """One declared claim as written: each row of ``better`` beats each row of ``than`` on each metric;
    ``primary`` (one of ``metrics``) is judged, ``margin`` its equivalence margin (checked in
    :func:`check_claims`, so the error names the claim)."""

    name: str = Field(min_length=1)
    better: Union[str, list[str]]
    than: Union[str, list[str]]
    metrics: list[str]
    primary: Optional[str] = None
    margin: Any = None


class SweepFile(_Strict):
    name: Optional[str] = None
    description: Optional[str] = None
    base: Union[str, dict[str, Any]]
    seeds: Optional[list[int]] = None
    grid: Optional[dict[str, list[Any]]] = None
    zip: Optional[dict[str, list[Any]]] = None
    variants: Optional[list[VariantSpec]] = None
    select: SelectSpec = Field(default_factory=SelectSpec)
    report: ReportSpec = Field(default_factory=ReportSpec)
    claims: list[ClaimSpec] = Field(default_factory=list)
    resources: ResourcesSpec = Field(default_factory=ResourcesSpec)
    retries: int = Field(1, ge=0)
    store: str = "runs"
    eval_on: list[EvalOnSpec] = Field(default_factory=list)


# ---------------------------------------------------------------------------------------------
# the expanded result


@dataclass
class Variant:
    """One run of a sweep: a table row (``label``) at one ``seed``.

    ``overrides``: dotted key -> value for every key whose resolved value differs from the base.
    ``key``: the name of this run in the store index (``label``, or ``label@seed=N`` when the sweep
    has several seeds).
    """

    label: str
    display: str
    paper_row: Optional[str]
    seed: int
    id: str
    config: Config
    overrides: dict[str, Any]
    key: str
    sweep: str


@dataclass(frozen=True)
class Claim:
    """A validated claim: labels of rows of its sweep and registry metrics with a direction;
    ``primary``: the metric its verdicts are on (default: the first of ``metrics``), the others
    secondary; ``margin``: the smallest difference of the primary metric that matters, or None."""

    name: str
    better: tuple[str, ...]
    than: tuple[str, ...]
    metrics: tuple[str, ...]
    primary: str = ""
    margin: Optional[float] = None

    def __post_init__(self):
        if not self.primary:
            object.__setattr__(self, "primary", self.metrics[0])

    def comparisons(self) -> list[tuple[str, str, str]]:
        """(better label, than label, metric) for every pair and metric: pairs outer, metrics inner."""
        return [(b, t, m) for b in self.better for t in self.than for m in self.metrics]


@dataclass(frozen=True)
class SweepOptions:
    """What the command line changes in the sweeps it loads: ``overrides`` (``--set``: dotted key ->
    value, applied to every variant), ``seeds`` (``--seeds``, replacing the file's), ``only``
    (``--only``: labels or shell patterns to keep)."""

    overrides: dict = field(default_factory=dict)
    seeds: Optional[tuple[int, ...]] = None
    only: Optional[tuple[str, ...]] = None

    @property
    def empty(self) -> bool:
        return not self.overrides and self.seeds is None and not self.only


@dataclass
class SweepSpec:
    """One loaded sweep. ``store``: the run store its file names, an absolute path resolved against
    the file's folder. ``overrides``: the ``--set`` applied; ``extra_seeds``: ``--seeds`` beyond the
    file's; ``partial``: ``--only`` / ``--seeds`` left some of its runs out."""

    name: str
    path: Path
    spec_hash: str
    variants: list[Variant]
    select: SelectSpec
    report: ReportSpec
    store: Path
    resources: ResourcesSpec
    retries: int
    seeds: list[int]
    base_config: Config
    description: Optional[str] = None
    unset_env: list[tuple[str, str]] = field(default_factory=list)  # (key path, variable)
    claims: list[Claim] = field(default_factory=list)
    eval_on: list[EvalOnSpec] = field(default_factory=list)  # extra datasets (not part of spec_hash)
    overrides: dict = field(default_factory=dict)
    extra_seeds: list[int] = field(default_factory=list)
    partial: bool = False

    @property
    def index_name(self) -> str:
        """The name of this sweep in the store index: its name, or ``name[key=value,...]`` when
        ``--set`` or new seeds made other runs of it (they must not replace the file's own entry)."""
        changes = [f"{k}={json.dumps(v, separators=(',', ':'))}" for k, v in sorted(self.overrides.items())]
        if self.extra_seeds:
            changes.append("seeds=" + "+".join(map(str, self.seeds)))
        return f"{self.name}[{','.join(changes)}]" if changes else self.name

    def variant(self, label: str, seed: Optional[int] = None) -> Variant:
        """The variant with this label (and seed, required when the sweep has several)."""
        found = [v for v in self.variants if v.label == label and (seed is None or v.seed == seed)]
        if len(found) != 1:
            raise SweepError(f"{self.path}: no single variant labelled {label!r}"
                             + (f" with seed {seed}" if seed is not None else "")
                             + f" (labels: {', '.join(sorted({v.label for v in self.variants}))})")
        return found[0]


# ---------------------------------------------------------------------------------------------
# helpers

_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")
_PLACEHOLDER = re.compile(r"\{([A-Za-z_][\w.]*)(?::([^{}]*))?\}")


def _interpolate(obj: Any, path: str, unset: list[tuple[str, str]]) -> Any:
    """Replace ``${VAR}`` / ``${VAR:-default}`` in every string of ``obj``; unset -> None (recorded)."""
    if isinstance(obj, dict):
        return {k: _interpolate(v, f"{path}.{k}" if path else str(k), unset) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_interpolate(v, f"{path}[{i}]", unset) for i, v in enumerate(obj)]
    if not isinstance(obj, str) or "${" not in obj:
        return obj
    missing = []

    def sub(m: re.Match) -> str:
        value = os.environ.get(m.group(1))
        if value is None or value == "":
            if m.group(2) is not None:
                return m.group(2)
            missing.append(m.group(1))
            return ""
        return value

    out = _ENV.sub(sub, obj)
    if missing:
        unset.extend((path, var) for var in missing)
        return None
    return out


def _fmt(value: Any) -> str:
    """Compact text of an axis value for auto labels (``1e-4`` -> ``0.0001``, lists joined by ``+``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "+".join(_fmt(v) for v in value)
    return str(value)


def _short_names(keys: list[str]) -> dict[str, str]:
    names = {}
    for key in keys:
        parts = key.split(".")
        names[key] = parts[-2] if parts[-1] == "value" and len(parts) > 1 else parts[-1]
    counts: dict[str, int] = {}
    for s in names.values():
        counts[s] = counts.get(s, 0) + 1
    return {k: (s if counts[s] == 1 else k) for k, s in names.items()}


def _render(template: str, row: dict[str, Any], shorts: dict[str, str], where: str) -> str:
    """Fill ``{key}`` / ``{key:fmt}`` placeholders from the row (dotted key or its short name)."""
    lookup = dict(row)
    lookup.update({shorts[k]: v for k, v in row.items()})

    def sub(m: re.Match) -> str:
        name, spec = m.group(1), m.group(2)
        if name not in lookup:
            expected = ", ".join(sorted(lookup)) or "none: this variant has no grid or zip axes"
            raise SweepError(f"{where}: unknown placeholder {{{name}}}: expected one of the axis keys ({expected})")
        value = lookup[name]
        if spec:
            try:
                return format(value, spec)
            except (TypeError, ValueError) as exc:
                raise SweepError(f"{where}: placeholder {{{name}:{spec}}}: {exc}") from None
        return "+".join(map(str, value)) if isinstance(value, list) else str(value)

    return _PLACEHOLDER.sub(sub, template)


def _has_placeholder(text: Optional[str]) -> bool:
    return bool(text) and bool(_PLACEHOLDER.search(text))


def _axis_rows(grid: Optional[dict], zip_: Optional[dict], source: str, where: str) -> list[dict[str, Any]]:
    """Rows of one axis block: zip rows (outer) x cartesian product of the grid (keys in order)."""
    prefix = f"{source}: {where}." if where else f"{source}: "
    if grid is not None and not grid:
        raise SweepError(f"{prefix}grid: empty grid: expected at least one dotted key with a list of values")
    if zip_ is not None and not zip_:
        raise SweepError(f"{prefix}zip: empty zip: expected at least one dotted key with a list of values")
    grid, zip_ = grid or {}, zip_ or {}
    for key, values in grid.items():
        if not values:
            raise SweepError(f"{prefix}grid.{key}: empty list: expected at least one value")
    for key, values in zip_.items():
        if not values:
            raise SweepError(f"{prefix}zip.{key}: empty list: expected at least one value")
    both = sorted(set(grid) & set(zip_))
    if both:
        raise SweepError(f"{prefix}grid/zip: key {both[0]} is in both: expected each key on one axis only")
    lengths = {k: len(v) for k, v in zip_.items()}
    if len(set(lengths.values())) > 1:
        detail = ", ".join(f"{k} has {n}" for k, n in lengths.items())
        raise SweepError(f"{prefix}zip: lists of unequal length ({detail}): expected equal lengths")
    zip_rows = [dict(zip(zip_, values)) for values in zip(*zip_.values())] if zip_ else [{}]
    grid_rows = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else [{}]
    return [{**z, **g} for z in zip_rows for g in grid_rows]


def _pydantic_error(exc: ValidationError, source: str) -> SweepError:
    lines = []
    for err in exc.errors():
        loc = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in err["loc"]).replace(".[", "[")
        kind = {"extra_forbidden": "unknown key", "missing": "missing: a required key"}.get(
            err.get("type"), err.get("msg", err.get("type")))
        got = err.get("input")
        got_s = "" if isinstance(got, dict) or err.get("type") == "missing" else f" (got {got!r})"
        lines.append(f"{source}: {loc or '<root>'}: {kind}{got_s}")
    return SweepError("\n".join(lines))


def _reference_rows(table: str) -> list[str]:
    data = yaml.safe_load(REFERENCE_TABLES.read_text()) or {}
    return [row["name"] for row in data.get(table, {}).get("rows", [])]


# ---------------------------------------------------------------------------------------------
# loading


def _load_base(base: Union[str, dict], spec_path: Path, unset: list) -> tuple[dict, Config]:
    try:
        raw = load_raw(base, _base_dir=spec_path.parent)
    except ConfigError as exc:
        raise SweepError(f"{spec_path}: base: {exc}") from None
    raw = _interpolate(raw, "base", unset)
    try:
        cfg = validate(raw, f"{spec_path}: base")
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    return raw, cfg


def parse_sweep_file(path: Path) -> tuple[SweepFile, list[tuple[str, str]]]:
    """Read and validate the structure of one sweep file, ``${VAR}`` interpolated; also the unset
    variables as (key path, VAR) (the base file's are added when it is loaded)."""
    if not path.is_file():
        raise SweepError(f"{path}: sweep spec file does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise SweepError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise SweepError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    if "base" not in data and not {"variants", "grid", "zip"} & set(data):
        raise SweepError(f"{path}: base: missing: expected a sweep spec (base, variants, grid, zip); "
                         "this looks like a configuration file (pass it as a sweep's base instead)")
    unset: list[tuple[str, str]] = []
    data = _interpolate(data, "", unset)
    try:
        return SweepFile.model_validate(data), unset
    except ValidationError as exc:
        raise _pydantic_error(exc, str(path)) from None


def _seeds(sf: SweepFile, base_cfg: Config, path: Path, given: Optional[tuple[int, ...]] = None) -> list[int]:
    """The seeds to run: ``given`` (``--seeds``) when set, else the file's ``seeds:``, else the base's."""
    seeds = list(given) if given is not None else sf.seeds if sf.seeds is not None else [base_cfg.seed]
    where = "--seeds" if given is not None else f"{path}: seeds"
    if not seeds:
        raise SweepError(f"{where}: empty list: expected at least one integer seed")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"{where}: duplicates in {seeds}: expected distinct seeds")
    return seeds


@dataclass
class SweepRow:
    """One table row before seeds: its names and its overrides over the base."""

    label: str
    display: str
    paper_row: Optional[str]
    overrides: dict[str, Any]
    where: str  # its place in the file, for error messages (``variants[2]``)


def _row_names(vs: VariantSpec, axes: dict[str, Any], shorts: dict[str, str], where: str) -> tuple:
    """(label, display, paper_row) of the row of ``vs`` at axis values ``axes``: templates filled,
    or ``/<short>=<value>,...`` appended when the variant has axes."""
    auto = ",".join(f"{shorts[k]}={_fmt(v)}" for k, v in axes.items())
    if vs.label and _has_placeholder(vs.label):
        label = _render(vs.label, axes, shorts, f"{where}.label")
    elif vs.label:
        label = f"{vs.label}/{auto}" if auto else vs.label
    else:
        label = auto or "base"
    if vs.display and _has_placeholder(vs.display):
        display = _render(vs.display, axes, shorts, f"{where}.display")
    elif vs.display:
        display = f"{vs.display} ({auto})" if auto else vs.display
    else:
        display = label
    paper_row = (_render(vs.paper_row, axes, shorts, f"{where}.paper_row")
                 if _has_placeholder(vs.paper_row) else vs.paper_row)
    return label, display, paper_row


def _variant_rows(sf: SweepFile, vs: VariantSpec, where: str, path: Path, top_rows: list[dict],
                  ref_rows: Optional[list[str]]) -> list[SweepRow]:
    """The rows of one variant entry: top-level axes (outer) times its own axes."""
    listed = sf.variants is not None
    top_keys = list((sf.grid or {}).keys()) + list((sf.zip or {}).keys())
    own_rows = _axis_rows(vs.grid, vs.zip, str(path), where if listed else "")
    own_keys = list((vs.grid or {}).keys()) + list((vs.zip or {}).keys())
    for key in list(vs.overrides) + own_keys:
        if key in top_keys:
            raise SweepError(f"{path}: {where}: {key}: also a top-level grid/zip axis: "
                             "expected each key set in one place")
        if key == "seed" and sf.seeds is not None:
            raise SweepError(f"{path}: {where}: seed: set by seeds: expected seeds in one place only")
    if not top_keys + own_keys and not vs.label and listed:
        raise SweepError(f"{path}: {where}.label: missing: expected a label (required for a variant "
                         "without grid or zip axes)")
    shorts = _short_names(top_keys + own_keys)
    rows = []
    for top in top_rows:
        for own in own_rows:
            label, display, paper_row = _row_names(vs, {**top, **own}, shorts, f"{path}: {where}")
            if ref_rows is not None and paper_row is not None and paper_row not in ref_rows:
                raise SweepError(f"{path}: {where}.paper_row: {paper_row!r} is not a row of reference "
                                 f"{sf.report.reference}: expected one of {ref_rows}")
            rows.append(SweepRow(label, display, paper_row, {**top, **vs.overrides, **own}, where))
    return rows


def expand_rows(sf: SweepFile, path: Path) -> list[SweepRow]:
    """Every table row of the sweep in expansion order (see the module docstring), labels unique."""
    top_rows = _axis_rows(sf.grid, sf.zip, str(path), "")
    if sf.seeds is not None and "seed" in {**(sf.grid or {}), **(sf.zip or {})}:
        raise SweepError(f"{path}: grid/zip: seed: set by seeds: expected seeds in one place only")
    vspecs = sf.variants if sf.variants is not None else [VariantSpec()]
    if not vspecs:
        raise SweepError(f"{path}: variants: empty list: expected at least one variant")
    ref_rows = _reference_rows(sf.report.reference) if sf.report.reference else None
    rows: list[SweepRow] = []
    seen_labels: dict[str, str] = {}
    for i, vs in enumerate(vspecs):
        where = f"variants[{i}]" if sf.variants is not None else "<sweep>"
        for row in _variant_rows(sf, vs, where, path, top_rows, ref_rows):
            if row.label in seen_labels:
                raise SweepError(f"{path}: {where}.label: duplicate variant label {row.label!r} "
                                 f"(also {seen_labels[row.label]}): expected unique labels")
            seen_labels[row.label] = where
            rows.append(row)
    return rows


def _row_variants(row: SweepRow, seeds: list[int], seeded: bool, base: tuple[dict, Config], name: str,
                  path: Path, cli: Optional[dict] = None, multi_seed: Optional[bool] = None) -> list[Variant]:
    """The runs of one row, one per seed (``seeded``: the sweep lists ``seeds``, so each sets ``seed``).
    ``cli``: ``--set`` overrides, applied last; ``multi_seed``: index keys carry ``@seed=N``
    (default: when there are several seeds)."""
    base_raw, base_cfg = base
    multi_seed = len(seeds) > 1 if multi_seed is None else multi_seed
    variants = []
    for seed in seeds:
        overrides = {**row.overrides, "seed": seed} if seeded else dict(row.overrides)
        overrides.update(cli or {})
        source = f"{path}: {row.where} ({row.label})"
        try:
            cfg = validate(apply_overrides(base_raw, overrides, source), source)
        except ConfigError as exc:
            raise SweepError(str(exc)) from None
        key = f"{row.label}@seed={cfg.seed}" if multi_seed else row.label
        variants.append(Variant(label=row.label, display=row.display, paper_row=row.paper_row, seed=cfg.seed,
                                id=config_hash(cfg), config=cfg, overrides=config_diff(base_cfg, cfg),
                                key=key, sweep=name))
    return variants


def _labels(value: Union[str, list[str]], where: str, rows: dict[str, list[str]]) -> tuple[str, ...]:
    """A claim's ``better`` or ``than``: one label or a list of them, each a row of the sweep."""
    labels = [value] if isinstance(value, str) else list(value)
    if not labels:
        raise SweepError(f"{where}: empty list: expected a variant label or a list of labels")
    for label in labels:
        if label not in rows:
            raise SweepError(f"{where}: unknown variant label {label!r}: expected one of {', '.join(rows)}")
    if len(set(labels)) != len(labels):
        raise SweepError(f"{where}: label listed twice in {labels}")
    return tuple(labels)


def _claim_metric(name: str, where: str, labels: tuple[str, ...], rows: dict[str, list[str]]) -> str:
    """A registry metric with a direction that every row of the claim computes."""
    try:
        metric = get_metric(name)
    except MetricError as exc:
        raise SweepError(f"{where}: {exc}") from None
    if metric.direction is None:
        raise SweepError(f"{where}: {name} has no direction ({metric.description}): a claim needs a metric "
                         "where lower or higher is better")
    for label in labels:
        if metric.task not in rows[label]:
            raise SweepError(f"{where}: {name} needs the {metric.task} task, which row {label!r} does not "
                             f"have (model.tasks: {rows[label]})")
    return name


def check_claims(claims: list[ClaimSpec], variants: list[Variant], path: Path) -> list[Claim]:
    """Validate declared claims against the sweep's rows (label -> tasks of its runs); a
    :class:`SweepError` names the file, the claim and what was expected."""
    rows = {v.label: list(v.config.model.tasks) for v in variants}
    out, names = [], set()
    for i, spec in enumerate(claims):
        where = f"{path}: claims[{i}] ({spec.name!r})"
        if spec.name in names:
            raise SweepError(f"{where}.name: duplicate claim name: expected unique names")
        names.add(spec.name)
        better = _labels(spec.better, f"{where}.better", rows)
        than = _labels(spec.than, f"{where}.than", rows)
        both = [label for label in better if label in than]
        if both:
            raise SweepError(f"{where}: row {both[0]!r} is in both better and than: a row is not compared with itself")
        if not spec.metrics:
            raise SweepError(f"{where}.metrics: empty list: expected at least one metric")
        if len(set(spec.metrics)) != len(spec.metrics):
            raise SweepError(f"{where}.metrics: metric listed twice in {spec.metrics}")
        metrics = tuple(_claim_metric(m, f"{where}.metrics", better + than, rows) for m in spec.metrics)
        if spec.primary is not None and spec.primary not in metrics:
            raise SweepError(f"{where}.primary: {spec.primary!r} is not one of the claim's metrics: expected one of "
                             f"{', '.join(metrics)}")
        out.append(Claim(spec.name, better, than, metrics, spec.primary or metrics[0],
                         _claim_margin(spec.margin, f"{where}.margin")))
    return out


def _claim_margin(value: Any, where: str) -> Optional[float]:
    """A claim's ``margin``: None, or a finite number > 0 (in the primary metric's units)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise SweepError(f"{where}: {value!r}: expected a number > 0, the smallest difference of the primary "
                         "metric that matters")
    return float(value)


def spec_hash(name: str, select: SelectSpec, report: ReportSpec, variants: list[Variant],
              claims: tuple[Claim, ...] = ()) -> str:
    """12 hex digits over what a sweep's results mean: its name, selection rule, report, claims and
    each run's key, id and names (not its description, store, resources or retries). A sweep without
    claims hashes as before claims existed."""
    content = {"name": name, "select": select.model_dump(), "report": report.model_dump(),
               "variants": [[v.key, v.id, v.display, v.paper_row] for v in variants]}
    if claims:
        content["claims"] = [[c.name, c.better, c.than, c.metrics, c.primary, c.margin] for c in claims]
    blob = json.dumps(content, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _apply_cli_overrides(base: tuple[dict, Config], overrides: dict, path: Path) -> tuple[dict, Config]:
    """The base with ``--set`` applied (so the table's "differs from base" leaves them out)."""
    if not overrides:
        return base
    for key in overrides:
        if key == "seed":
            raise SweepError("--set seed: the seeds of a sweep are set with --seeds 0,1,...")
        try:
            check_key(key, "--set")
        except ConfigError as exc:
            raise SweepError(str(exc)) from None
    raw = apply_overrides(base[0], overrides, "--set")
    try:
        return raw, validate(raw, f"{path}: base with --set")
    except ConfigError as exc:
        raise SweepError(str(exc)) from None


def load_sweep(path: Union[str, Path], options: Optional[SweepOptions] = None) -> SweepSpec:
    """Read, validate and expand one sweep file. Raises :class:`SweepError` before anything runs.

    Parsing (:func:`parse_sweep_file`, the base), expansion (:func:`expand_rows` into table rows,
    then one run per seed), the claims' check (:func:`check_claims`) and hashing (:func:`spec_hash`)
    are separate steps. ``options``: the command line's ``--set`` and ``--seeds`` (``--only`` is
    applied by :func:`load_sweeps`)."""
    path = Path(path)
    options = options or SweepOptions()
    sf, unset = parse_sweep_file(path)
    base_raw, base_cfg = _apply_cli_overrides(_load_base(sf.base, path, unset), options.overrides, path)
    name = sf.name or path.stem
    declared = _seeds(sf, base_cfg, path)
    seeds = _seeds(sf, base_cfg, path, options.seeds)
    seeded = sf.seeds is not None or options.seeds is not None
    variants = [v for row in expand_rows(sf, path)
                for v in _row_variants(row, seeds, seeded, (base_raw, base_cfg), name, path, options.overrides,
                                       multi_seed=len(declared) > 1 or len(seeds) > 1)]
    resolve_dependencies(variants, base_cfg, path)  # data.lumen_labels.from -> the dependency's id
    claims = check_claims(sf.claims, variants, path)
    extra_seeds = sorted(set(seeds) - set(declared))
    return SweepSpec(name=name, path=path, spec_hash=spec_hash(name, sf.select, sf.report, variants, tuple(claims)),
                     variants=variants, select=sf.select, report=sf.report, store=store_path(path, sf.store),
                     resources=sf.resources, retries=sf.retries, seeds=seeds, base_config=base_cfg,
                     description=sf.description, unset_env=unset, claims=claims, eval_on=sf.eval_on,
                     overrides=dict(options.overrides), extra_seeds=extra_seeds, partial=set(seeds) < set(declared))


def store_path(spec_path: Path, store: str) -> Path:
    """The run store a spec names: ``store`` relative to the spec file's folder (absolute as given)."""
    return Path(os.path.abspath(Path(spec_path).parent / Path(store).expanduser()))


def store_root(specs: list[SweepSpec], explicit: Union[str, Path, None] = None) -> Path:
    """The one run store of ``specs``: ``explicit`` (``--store``, relative to the working folder) when
    given, else the store their files name (a :class:`SweepError` when they name different ones)."""
    if explicit is not None:
        return Path(os.path.abspath(Path(explicit).expanduser()))
    roots = {s.store for s in specs}
    if len(roots) > 1:
        named = ", ".join(f"{s.path}: {s.store}" for s in specs)
        raise SweepError(f"store: the sweeps name different stores ({named}): pass --store")
    return roots.pop()



def store_for(specs: list[SweepSpec], root: Union[str, Path, None] = None,
              lease_timeout: float = DEFAULT_TIMEOUT_S) -> RunStore:
    """The run store of these sweeps: ``root`` when given (``--store``, relative to the working
    folder), else the one folder their ``store:`` keys name (each relative to its spec file); a
    :class:`SweepError` when they name different ones (:func:`store_root`)."""
    return RunStore(store_root(specs, root), lease_timeout=lease_timeout)

def _label_matches(pattern: str, labels: list[str]) -> list[str]:
    return [lb for lb in labels if lb == pattern or fnmatch.fnmatchcase(lb, pattern)]


def only_labels(specs: list[SweepSpec], only: tuple[str, ...]) -> None:
    """Keep the variants whose label is one of ``only`` (exact labels or shell patterns such as
    ``softennet*``; an entry may also be a comma-separated list); a :class:`SweepError` listing the
    labels for an entry that matches none."""
    labels = list(dict.fromkeys(v.label for s in specs for v in s.variants))
    patterns = []
    for entry in only:
        # a label may itself hold commas (auto labels: name/a=1,b=2): whole entry first
        patterns += [entry] if _label_matches(entry, labels) else [p.strip() for p in entry.split(",") if p.strip()]
    unknown = [p for p in patterns if not _label_matches(p, labels)]
    if unknown:
        raise SweepError(f"--only: unknown label {unknown[0]!r}: expected one of {', '.join(labels)}")
    keep = {lb for p in patterns for lb in _label_matches(p, labels)}
    for spec in specs:
        kept = [v for v in spec.variants if v.label in keep]
        if len(kept) != len(spec.variants):
            spec.variants, spec.partial = kept, True
            spec.spec_hash = spec_hash(spec.name, spec.select, spec.report, kept, tuple(spec.claims))


def load_sweeps(paths: list[Union[str, Path]], options: Optional[SweepOptions] = None) -> list[SweepSpec]:
    """Load several sweeps (their names must be distinct: they key the store index), with the
    command line's ``options`` (``--set``, ``--seeds``, ``--only``)."""
    if not paths:
        raise SweepError("no sweep spec given: expected at least one sweeps/*.yaml file")
    options = options or SweepOptions()
    specs = [load_sweep(p, options) for p in paths]
    by_name: dict[str, Path] = {}
    for spec in specs:
        if spec.name in by_name:
            raise SweepError(f"{spec.path}: name: {spec.name!r} is also the name of {by_name[spec.name]}: "
                             "expected distinct sweep names (set name: in one of them)")
        by_name[spec.name] = spec.path
    if options.only:
        only_labels(specs, options.only)
    return specs


def unique_variants(specs: list[SweepSpec]) -> list[Variant]:
    """Every distinct run (by id) of these sweeps, first occurrence first."""
    seen, out = set(), []
    for spec in specs:
        for v in spec.variants:
            if v.id not in seen:
                seen.add(v.id)
                out.append(v)
    return out


def with_data_root(specs: list[SweepSpec], root: Union[str, Path]) -> None:
    """Point every variant at ``root`` (``data.root`` is not part of the id, so ids are unchanged)."""
    for spec in specs:
        for v in spec.variants:
            v.config = v.config.model_copy(update={"data": v.config.data.model_copy(update={"root": str(root)})})
        spec.unset_env = [(k, var) for k, var in spec.unset_env if not k.endswith("data.root")]


__all__ = ["SweepSpec", "SweepOptions", "Variant", "SweepError", "SelectSpec", "ReportSpec", "ResourcesSpec", "Claim",
           "ClaimSpec", "EvalOnSpec", "check_claims", "load_sweep", "load_sweeps", "parse_sweep_file", "expand_rows",
           "SweepRow", "spec_hash", "unique_variants", "with_data_root", "config_diff", "store_path", "store_root",
           "store_for", "only_labels"]
