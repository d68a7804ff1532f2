"""Where a TFLite graph runs under LiteRT's GPU delegate: the delegate's own log, and the graph it was said of.

The delegate prints which op types it refuses and why ("STRIDED_SLICE: Slice does not support
shrink_axis_mask parameter.") and how many ops it took ("123 operations will run on the GPU, and the
remaining 59 operations will run on the CPU."), but neither which ops of a type nor the partitions. Both
follow from the graph: the refused nodes are the nodes of a refused type (for a reason that names an
option, the nodes that set it); the graph is cut into node subsets the way TFLite's partitioner cuts it
(``PartitionGraphIntoIndependentNodeSubsets``: each subset the nodes of one kind whose inputs are ready);
the delegate takes its largest GPU-capable subset (the GPU delegate's ``max_delegated_partitions`` is 1),
every other node runs on the CPU. :func:`placement` checks that this reproduces the delegate's own count
and says so (``counts_match``); when it does not, only the delegate's totals are reported.

Pure but for :func:`graph_nodes` (reads the file; ``ai_edge_litert``'s flatbuffer schema, imported there).
"""
from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

_REFUSED_HEAD = "Following operations are not supported by GPU delegate:"
_COUNTS = re.compile(r"(\d+) operations will run on the GPU, and the remaining (\d+) operations? will run on the CPU")
_ADAPTER = re.compile(r"Selected adapter: ([^\r\n]+)")
_REFUSED_LINE = re.compile(r"^([A-Z][A-Z0-9_]*): ?(.*)$")
_EVIDENCE = re.compile(r"Selected adapter|not supported by GPU delegate|operations will run on the GPU|"
                       r"No adapters found|Validation error|Failed to initialize WebGPU")
# a refusal whose reason names an option applies to the nodes that set it
_OPTION_REASONS = {("STRIDED_SLICE", "shrink_axis_mask"): lambda n: bool(n.shrink_axis_mask)}


@dataclass(frozen=True)
class Node:
    op: str                         # builtin op name as the delegate prints it ("CONV_2D"), or a custom op's code
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    shrink_axis_mask: int = 0       # STRIDED_SLICE's option (a refusal reason names it)


def graph_nodes(path: Path) -> list[Node]:
    """The nodes of the file's first subgraph in execution order."""
    from ai_edge_litert import schema_py_generated as s
    names = {v: k for k, v in vars(s.BuiltinOperator).items() if not k.startswith("_")}
    model = s.Model.GetRootAsModel(Path(path).read_bytes(), 0)
    if not model.SubgraphsLength():
        return []
    g = model.Subgraphs(0)
    out = []
    for i in range(g.OperatorsLength()):
        op = g.Operators(i)
        code = model.OperatorCodes(op.OpcodeIndex())
        builtin = max(code.BuiltinCode(), code.DeprecatedBuiltinCode())
        name = names.get(builtin, str(builtin))
        if name == "CUSTOM" and code.CustomCode():
            name = code.CustomCode().decode(errors="replace")
        shrink = 0
        if name == "STRIDED_SLICE" and op.BuiltinOptionsType() == s.BuiltinOptions.StridedSliceOptions:
            table = op.BuiltinOptions()
            opts = s.StridedSliceOptions()
            opts.Init(table.Bytes, table.Pos)
            shrink = int(opts.ShrinkAxisMask())
        ins = tuple(int(t) for t in op.InputsAsNumpy()) if op.InputsLength() else ()
        outs = tuple(int(t) for t in op.OutputsAsNumpy()) if op.OutputsLength() else ()
        out.append(Node(name, ins, outs, shrink))
    return out


def parse_delegate_log(text: str) -> dict:
    """What the native log says: the adapter Dawn selected, refused op types with their reasons, the GPU/CPU op
    counts, whether no adapter was found, and those lines themselves (``lines``)."""
    refused: dict[str, str] = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if _REFUSED_HEAD in line:
            for nxt in lines[i + 1:]:
                m = _REFUSED_LINE.match(nxt.strip())
                if not m or _COUNTS.search(nxt):
                    break
                refused.setdefault(m.group(1), m.group(2).strip())
    counts = _COUNTS.findall(text)
    adapter = _ADAPTER.search(text)
    said = [ln.strip() for ln in lines if _EVIDENCE.search(ln) or (refused and _REFUSED_LINE.match(ln.strip())
                                                                  and ln.split(":")[0].strip() in refused)]
    return {"adapter": adapter.group(1).strip() if adapter else None, "refused": refused,
            "gpu_ops": int(counts[-1][0]) if counts else None, "cpu_ops": int(counts[-1][1]) if counts else None,
            "no_adapter": "No adapters found" in text or "Found no drivers" in text, "lines": said[:20]}


def adapter_fields(line: str | None) -> dict:
    """``"llvmpipe (LLVM 15.0.6, 256 bits), arch=software, vendor=mesa, backend=Vulkan, adapterType=CPU / Software"``
    -> {"name", "arch", "vendor", "backend", "adapter_type"}."""
    if not line:
        return {}
    name, _, rest = line.partition(", arch=")
    fields = dict(re.findall(r"(\w+)=([^,]+)", "arch=" + rest)) if rest else {}
    return {"name": name.strip(), "arch": fields.get("arch"), "vendor": fields.get("vendor"),
            "backend": fields.get("backend"), "adapter_type": (fields.get("adapterType") or "").strip() or None}


def refused_nodes(nodes: list[Node], refused: dict[str, str]) -> list[bool]:
    """Per node: does the delegate refuse it (its type is refused, and for an option's reason, it sets it)?"""
    out = []
    for n in nodes:
        reason = refused.get(n.op)
        if reason is None:
            out.append(False)
            continue
        rule = next((f for (op, word), f in _OPTION_REASONS.items() if op == n.op and word in reason), None)
        out.append(rule(n) if rule else True)
    return out


def node_subsets(nodes: list[Node], gpu: list[bool]) -> list[tuple[bool, list[int]]]:
    """[(on GPU?, node indices)]: TFLite's partition of the graph into subsets of one kind, in dependency order."""
    produced = {t for n in nodes for t in n.outputs}
    ready: set[int] = set()
    done = [False] * len(nodes)
    subsets: list[tuple[bool, list[int]]] = []
    while not all(done):
        kind, members, moved = None, [], True
        while moved:
            moved = False
            for i, n in enumerate(nodes):
                if done[i] or any(t in produced and t not in ready for t in n.inputs if t >= 0):
                    continue
                kind = gpu[i] if kind is None else kind
                if gpu[i] == kind:
                    done[i], moved = True, True
                    members.append(i)
                    ready.update(n.outputs)
        if not members:
            break           # a node waits on a tensor no node ready can make (not a well-formed graph)
        subsets.append((bool(kind), members))
    return subsets


def placement(nodes: list[Node], refused: dict[str, str], gpu_ops: int | None, cpu_ops: int | None) -> dict:
    """Per op type, the nodes on the CPU, the refused ones, and the partitions, as the delegate placed them.

    ``counts_match``: the reconstruction gives the delegate's own GPU/CPU counts (else only those are reported)."""
    subsets = node_subsets(nodes, [not r for r in refused_nodes(nodes, refused)])
    capable = [s for s in subsets if s[0]]
    taken = max(capable, key=lambda s: len(s[1]), default=None)
    on_gpu = set(taken[1]) if taken else set()
    match = gpu_ops is not None and len(on_gpu) == gpu_ops and (cpu_ops is None or len(nodes) - len(on_gpu) == cpu_ops)
    refused_flags = refused_nodes(nodes, refused)
    # execution segments after delegation: the delegated subset, and runs of CPU subsets between
    segments: list[bool] = []
    for s in subsets:
        on = s is taken
        if not segments or on or segments[-1]:
            segments.append(on)
    out = {"ops": len(nodes), "gpu_ops": gpu_ops if not match else len(on_gpu),
           "cpu_ops": cpu_ops if not match else len(nodes) - len(on_gpu), "counts_match": match,
           "refused_ops": dict(Counter(n.op for n, r in zip(nodes, refused_flags) if r)) if match else {},
           "cpu_op_types": {}, "partitions": None, "gpu_capable_partitions": len(capable) if match else None}
    if match:
        out["cpu_op_types"] = dict(Counter(n.op for i, n in enumerate(nodes) if i not in on_gpu).most_common())
        out["partitions"] = {"gpu": segments.count(True), "cpu": segments.count(False)}
    return out


def cpu_summary(d: dict, limit: int = 6) -> str:
    """``DEQUANTIZE x49, STRIDED_SLICE x2, ...`` (the ops on the CPU by type), or the refused types when only the
    delegate's totals are known."""
    types = d.get("cpu_op_types") or {}
    if types:
        items = sorted(types.items(), key=lambda kv: -kv[1])
        text = ", ".join(f"{k} x{n}" for k, n in items[:limit])
        return text + (f", {len(items) - limit} more types" if len(items) > limit else "")
    return ", ".join(f"{k} ({v})" if v else k for k, v in (d.get("refused_op_types") or {}).items())
