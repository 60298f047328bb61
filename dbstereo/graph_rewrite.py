"""A rewrite of an exported ONNX graph that changes nothing it computes: gather indices as int32
where PyTorch insists on int64 (net/export.py applies it to every export). Torch-free; needs the
``onnx`` package."""

from __future__ import annotations


def _index(graph):
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    return producer, consumers


def gather_indices_int32(model) -> int:
    """Casts to int64 whose only consumers take them as GatherElements indices now cast to int32
    (PyTorch's gather only takes int64; onnxruntime and TensorRT take both, and the
    full-resolution stages' index planes are as large as the image times the hypotheses: half
    the bytes written and read). In place; returns how many Casts changed."""
    from onnx import TensorProto

    g = model.graph
    _, consumers = _index(g)
    outputs = {o.name for o in g.output}
    count = 0
    for n in g.node:
        if n.op_type != "Cast":
            continue
        to = next((a for a in n.attribute if a.name == "to"), None)
        users = consumers.get(n.output[0], [])
        if (to is None or to.i != TensorProto.INT64 or not users or n.output[0] in outputs
                or not all(u.op_type == "GatherElements" and list(u.input).index(n.output[0]) == 1 for u in users)):
            continue
        to.i = TensorProto.INT32
        count += 1
        for vi in g.value_info:
            if vi.name == n.output[0]:
                vi.type.tensor_type.elem_type = TensorProto.INT32
    return count
