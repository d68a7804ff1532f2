"""Graph walks shared by the ONNX and TFLite exporters."""
from __future__ import annotations


def output_heads(outputs, producer: dict, head_ops: set[str], pass_through: set[str]) -> list[str]:
    """Labels of the ``head_ops`` nodes that feed a graph output through ``pass_through`` ops only
    (element-wise/shape ops): the model's output head. ``producer`` maps a tensor to
    ``(op type, input tensors, label)`` of the node that writes it."""
    heads, todo, seen = [], list(outputs), set()
    while todo:
        t = todo.pop()
        if t in seen or t not in producer:
            continue
        seen.add(t)
        kind, inputs, label = producer[t]
        if kind in head_ops:
            heads.append(label)
        elif kind in pass_through:
            todo.extend(inputs)
    return sorted(heads)
