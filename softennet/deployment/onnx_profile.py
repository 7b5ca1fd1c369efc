"""Where an exported graph spends its time: onnxruntime's profiler, summed per node type and per part.

:func:`profile_graph` runs a graph with ``SessionOptions.enable_profiling`` and reads the trace: one
``*_kernel_time`` event per node per run. Each node's time is its median over the timed runs (robust
to a stall on a shared machine); the table sums those medians by operator type and by network part.

Parts come from the exported graph, not from the optimised one onnxruntime runs: the torch.export
exporter records each node's module path (``pkg.torch.onnx.name_scopes`` metadata), the TorchScript
exporter puts it in the node name (``/model/depth_encoder/layer1/...``, where the two decoders'
levels share one name: ``decoders L<i>``). Parts are ``depth encoder``,
``lumen encoder``, ``depth decoder L<i>`` / ``lumen decoder L<i>`` (level i: upconvs and heads, see
``softennet/nets/decoders.py``), ``pathways L<i>`` (both directions) and ``outputs`` (depth conversion,
softmax). Nodes onnxruntime creates or renames while optimising (the NCHWc convolutions are named
after their output value, the layout reorders after nothing) take the part of the value they produce
or of their neighbours in the optimised graph, which is saved for this (``optimized_model_filepath``).
No torch here.
"""
from __future__ import annotations

import ast
import json
import os
import re
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Optional

import numpy as np

from softennet.deployment.onnxrt import make_session

_LEVEL = re.compile(r"(?:upconv[01]|dispconv)\.(\d)")
_PATHWAY = re.compile(r"(\d)_(?:lumen|depth)_to_")


def _scopes(node) -> list[str]:
    """The module path of an exported node: ['', 'model', 'model.depth_encoder', ...] or [] if unknown."""
    for prop in node.metadata_props:
        if prop.key == "pkg.torch.onnx.name_scopes":
            try:
                return list(ast.literal_eval(prop.value))
            except (ValueError, SyntaxError):
                return []
    if node.name.startswith("/"):  # TorchScript exporter: /model/depth_encoder/layer1/layer1.0/conv1/Conv
        parts = node.name.split("/")[1:-1]
        if not parts:  # a top-level operation (/Mul): outside every module, like torch.export's ['', 'mul']
            return ["", node.name.strip("/")]
        return ["", *(".".join(parts[:i + 1]) for i in range(len(parts)))]
    return []


def part_of_scopes(scopes: list[str]) -> Optional[str]:
    """The network part a module path belongs to (see the module doc), or None when it names none."""
    last = scopes[-1] if scopes else ""
    joined = " ".join(scopes)
    for task in ("depth", "lumen"):
        if f"{task}_encoder" in joined:
            return f"{task} encoder"
        if f"{task}_decoder" in joined:
            if "segconv" in joined:
                return f"{task} decoder L0"
            m = _LEVEL.search(joined)
            return f"{task} decoder L{m.group(1)}" if m else None
    if "pathways" in joined:
        m = _PATHWAY.search(joined)
        return f"pathways L{m.group(1)}" if m else "pathways"
    m = _LEVEL.search(joined)  # TorchScript names lose the decoder module: /model/upconv0.4/conv_1/Conv
    if m:
        return f"depth decoder L{m.group(1)}" if "dispconv" in joined else f"decoders L{m.group(1)}"
    if "segconv" in joined:
        return "lumen decoder L0"
    if len(scopes) == 2 and last and last != "model":  # top level, outside the network: the output heads
        return "outputs"
    return None


def node_parts(model) -> dict[str, str]:
    """Part of each node of an exported ``onnx.ModelProto``, by node name; nodes with no module of
    their own (the decoders' upsampling and concatenation) take the part of the node they feed."""
    parts = {n.name: part_of_scopes(_scopes(n)) for n in model.graph.node}
    _fill_from_neighbours(model.graph.node, parts)
    return parts


def _fill_from_neighbours(nodes, parts: dict, default: str = "other") -> None:
    """Give each node without a part the part of a consumer of its outputs, else of a producer of its
    inputs (repeated until nothing changes); what is left gets ``default``."""
    producer = {out: n.name for n in nodes for out in n.output}
    consumers: dict[str, list[str]] = defaultdict(list)
    for n in nodes:
        for inp in n.input:
            consumers[inp].append(n.name)
    changed = True
    while changed:
        changed = False
        for n in nodes:
            if parts.get(n.name):
                continue
            near = [c for out in n.output for c in consumers.get(out, [])]
            near += [producer[i] for i in n.input if i in producer]
            found = next((parts[m] for m in near if parts.get(m)), None)
            if found:
                parts[n.name] = found
                changed = True
    for n in nodes:
        parts[n.name] = parts.get(n.name) or default


def optimised_parts(exported, optimised) -> dict[str, str]:
    """Part of each node of onnxruntime's optimised graph, from the exported graph's parts."""
    base = node_parts(exported)
    made_by = {out: n.name for n in exported.graph.node for out in n.output}
    parts: dict[str, Optional[str]] = {}
    for n in optimised.graph.node:
        if n.name in base:
            parts[n.name] = base[n.name]
        elif n.name.endswith("_nchwc") and made_by.get(n.name[:-len("_nchwc")]) in base:
            parts[n.name] = base[made_by[n.name[:-len("_nchwc")]]]
        else:
            parts[n.name] = next((base[made_by[o]] for o in n.output if o in made_by), None)
    _fill_from_neighbours(optimised.graph.node, parts)
    return parts


def read_trace(path: Path) -> dict[str, list[tuple[str, float]]]:
    """Node events of an onnxruntime profile: {node name: [(op type, microseconds) per run]}."""
    events = json.loads(Path(path).read_text())
    nodes: dict[str, list] = defaultdict(list)
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            nodes[e["name"][:-len("_kernel_time")]].append((e["args"]["op_name"], float(e["dur"])))
    return nodes


def profile_graph(onnx_path: Path, runs: int = 10, warmup: int = 2, threads: Optional[int] = None,
                  optimization: str = "all", batch: int = 1, seed: int = 0) -> dict:
    """Profile ``onnx_path`` on ``runs`` random inputs (batch ``batch``, after ``warmup`` untimed runs).

    Returns ``{"runs", "threads", "optimization", "input_shape", "total_ms", "by_op": {op: ms},
    "by_part": {part: ms}, "nodes": {op: count}, "by_part_op": {part: {op: ms}}}``; times are per run,
    each node's median over the runs.
    """
    import onnx

    exported = onnx.load(str(onnx_path))
    with tempfile.TemporaryDirectory() as tmp:
        opt_path = Path(tmp) / "optimised.onnx"
        sess = make_session(onnx_path, threads, optimization=optimization, optimized_path=opt_path)
        x_info = sess.get_inputs()[0]
        shape = [batch, *x_info.shape[1:]]
        x = np.random.default_rng(seed).random(shape, dtype=np.float32)
        for _ in range(max(0, warmup)):
            sess.run(None, {x_info.name: x})
        sess = make_session(onnx_path, threads, optimization=optimization,
                            profile_prefix=str(Path(tmp) / "trace"))
        for _ in range(warmup + runs):
            sess.run(None, {x_info.name: x})
        trace = Path(sess.end_profiling())
        nodes = read_trace(trace)
        os.unlink(trace)
        parts = optimised_parts(exported, onnx.load(str(opt_path), load_external_data=False))
    by_op: dict[str, float] = defaultdict(float)
    by_part: dict[str, float] = defaultdict(float)
    by_part_op: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    count: dict[str, int] = defaultdict(int)
    for name, events in nodes.items():
        timed = [us for _, us in events[warmup:]] or [us for _, us in events]
        ms = float(np.median(timed)) / 1e3
        op = events[0][0]
        by_op[op] += ms
        by_part[parts.get(name, "other")] += ms
        by_part_op[parts.get(name, "other")][op] += ms
        count[op] += 1
    ordered = lambda d: dict(sorted(d.items(), key=lambda kv: -kv[1]))  # noqa: E731
    return {"runs": runs, "threads": sess.get_session_options().intra_op_num_threads,
            "optimization": optimization, "input_shape": shape, "total_ms": sum(by_op.values()),
            "by_op": ordered(by_op), "by_part": dict(sorted(by_part.items(), key=_part_order)),
            "nodes": dict(sorted(count.items())),
            "by_part_op": {k: ordered(v) for k, v in by_part_op.items()}}


def _part_order(item) -> tuple:
    name = item[0]
    rank = ["depth encoder", "lumen encoder", "depth decoder", "lumen decoder", "pathways", "outputs"]
    head = next((i for i, r in enumerate(rank) if name.startswith(r)), len(rank))
    level = re.search(r"L(\d)", name)
    return head, -(int(level.group(1)) if level else 9), name


def profile_table(profile: dict, top_ops: int = 12) -> list[str]:
    """Markdown lines: time per part and per operator type (ms per run and share of the total)."""
    total = profile["total_ms"] or 1.0
    lines = [f"Input {profile['input_shape']}, {profile['threads']} threads, graph optimisation "
             f"`{profile['optimization']}`, median of {profile['runs']} profiled runs per node; "
             f"sum over nodes {profile['total_ms']:.1f} ms.", "",
             "| part | ms | share |", "|---|---|---|"]
    lines += [f"| {k} | {v:.2f} | {v / total:.1%} |" for k, v in profile["by_part"].items()]
    lines += ["", "| operator | nodes | ms | share |", "|---|---|---|---|"]
    for k, v in list(profile["by_op"].items())[:top_ops]:
        lines.append(f"| {k} | {profile['nodes'][k]} | {v:.2f} | {v / total:.1%} |")
    return lines
