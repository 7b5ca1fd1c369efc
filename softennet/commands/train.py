"""``softennet train CONFIG --run-dir DIR``: train one configuration (resumes when DIR has a checkpoint)."""
from __future__ import annotations

import argparse
import json


def _parse_set(items: list[str]) -> dict:
    import yaml

    from softennet.errors import UserError

    out = {}
    for item in items or []:
        if "=" not in item:
            raise UserError(f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. model.pathway=conv")
        key, value = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def _run(args: argparse.Namespace) -> int:
    from softennet.config import config_hash, load_config
    from softennet.metric_registry import METRICS, PAPER_COLUMNS
    from softennet.train import train

    cfg = load_config(args.config, _parse_set(args.set))
    if args.device:
        cfg.device = args.device
    print(f"config {args.config} -> id {config_hash(cfg)}; run dir {args.run_dir}")
    metrics = train(cfg, args.run_dir, progress=False if args.quiet else None)
    if args.json:
        print(json.dumps(metrics, indent=2, sort_keys=True))
    else:
        shown = [METRICS[k] for k in PAPER_COLUMNS if k in metrics]
        print("test: " + "  ".join(f"{m.name}={m.format(metrics[m.name])}" for m in shown))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train one configuration into a run directory",
                       description="Train one configuration (preset name or YAML file) into --run-dir. "
                       "Rerunning on the same directory resumes from its last checkpoint.")
    p.add_argument("config", help="preset name (cpu, paper, paper_alpha_to_one) or a YAML config file")
    p.add_argument("--run-dir", required=True, help="output directory (config, metrics, checkpoints, log)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a dotted key (repeatable)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override the configured device")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final test metrics as JSON")
    p.set_defaults(func=_run)
