"""Rewrites of an exported ONNX graph that change nothing it computes: for models whose training
checkpoint is gone (dbstereo-s 1.0.0), channel softmaxes as exp/sum (onnxruntime's Softmax over a
non-last axis of NCHW is several times slower) and the confidence output that later exports make
in PyTorch (net/regression.py ``windowed_regression`` carried by net/upsampling.py); for every
export (net/export.py), gather indices as int32 where PyTorch insists on int64.

Torch-free; needs the ``onnx`` package. ``dbstereo rewrite-onnx --model DIR --output DIR``.
The confidence is found by the graph's own structure: the regression's ArgMax -> |c - mode| <= r
window over the logits, and the context upsampler's replicate-pad + 9 slices + nearest Resize +
weighted sum, which is cloned to carry the window mass exactly as it carries the disparity.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _index(graph):
    producer = {o: n for n in graph.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    return producer, consumers


def _const(graph, name: str, values: list[int]) -> str:
    from onnx import numpy_helper

    graph.initializer.append(numpy_helper.from_array(np.array(values, dtype=np.int64), name))
    return name


def softmax_as_exp(model) -> int:
    """Every Softmax(axis=1) becomes exp(x - max) / sum over axis 1, in place; returns how many."""
    from onnx import helper

    g = model.graph
    axes = "rewrite_axes_1"
    new_nodes, count = [], 0
    for n in g.node:
        axis = next((a.i for a in n.attribute if a.name == "axis"), -1)
        if n.op_type != "Softmax" or axis != 1:
            new_nodes.append(n)
            continue
        x, y, k = n.input[0], n.output[0], count
        new_nodes += [
            helper.make_node("ReduceMax", [x, axes], [f"sm{k}_max"], keepdims=1),
            helper.make_node("Sub", [x, f"sm{k}_max"], [f"sm{k}_shift"]),
            helper.make_node("Exp", [f"sm{k}_shift"], [f"sm{k}_exp"]),
            helper.make_node("ReduceSum", [f"sm{k}_exp", axes], [f"sm{k}_sum"], keepdims=1),
            helper.make_node("Div", [f"sm{k}_exp", f"sm{k}_sum"], [y]),
        ]
        count += 1
    if count:
        _const(g, axes, [1])
    del g.node[:]
    g.node.extend(new_nodes)
    return count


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


def add_confidence(model, name: str = "confidence") -> None:
    """Append the confidence output (B, H, W) to a graph that has none."""
    from onnx import TensorProto, helper

    g = model.graph
    producer, consumers = _index(g)
    (argmax,) = [n for n in g.node if n.op_type == "ArgMax"]
    logits = argmax.input[0]
    window = next(n for n in _descendants(argmax.output[0], consumers) if n.op_type == "LessOrEqual").output[0]
    # The context upsampler: a nearest Resize of a 9-way Concat of slices of one replicate Pad.
    resize = next(n for n in g.node if n.op_type == "Resize"
                  and any(a.name == "mode" and a.s == b"nearest" for a in n.attribute)
                  and producer[n.input[0]].op_type == "Concat" and len(producer[n.input[0]].input) == 9)
    pad = _ancestor_of_type(producer[resize.input[0]], "Pad", producer)
    mul = next(n for n in consumers[resize.output[0]] if n.op_type == "Mul")
    total = next(n for n in consumers[mul.output[0]] if n.op_type == "ReduceSum")
    keep = _between(g, pad, total, consumers, producer)

    axes = _const(g, "conf_axes_1", [1])
    added = [
        helper.make_node("ReduceMax", [logits, axes], ["conf_max"], keepdims=1),
        helper.make_node("Sub", [logits, "conf_max"], ["conf_shift"]),
        helper.make_node("Exp", ["conf_shift"], ["conf_exp"]),
        helper.make_node("ReduceSum", ["conf_exp", axes], ["conf_all"], keepdims=1),
        helper.make_node("Cast", [window], ["conf_window"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["conf_exp", "conf_window"], ["conf_inside"]),
        helper.make_node("ReduceSum", ["conf_inside", axes], ["conf_in"], keepdims=1),
        helper.make_node("Div", ["conf_in", "conf_all"], ["conf4"]),
    ]
    rename = {pad.input[0]: "conf4"}
    for n in keep:  # clone in graph order, every output renamed, the pad fed with conf4
        outs = [f"conf_{o}" for o in n.output]
        ins = [rename.get(i, i) for i in n.input]
        rename.update(dict(zip(n.output, outs, strict=True)))
        clone = helper.make_node(n.op_type, ins, outs, name=f"conf_{n.name}", domain=n.domain)
        clone.attribute.extend(n.attribute)
        added.append(clone)
    added.append(helper.make_node("Squeeze", [rename[total.output[0]], axes], [name]))
    g.node.extend(added)
    g.output.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", "height", "width"]))


def _descendants(start: str, consumers):
    seen, todo = [], [start]
    while todo:
        for n in consumers.get(todo.pop(), []):
            if n not in seen:
                seen.append(n)
                todo.extend(n.output)
    return seen


def _ancestor_of_type(node, op_type: str, producer):
    todo = [node]
    while todo:
        n = todo.pop()
        if n.op_type == op_type:
            return n
        todo.extend(producer[i] for i in n.input if i in producer)
    raise ValueError(f"no {op_type} above {node.name}")


def _between(graph, first, last, consumers, producer) -> list:
    """Nodes that descend from ``first`` and lead to ``last`` (both included), in graph order."""
    down = {id(n) for n in _descendants(first.output[0], consumers)} | {id(first)}
    up, todo = set(), [last]
    while todo:
        n = todo.pop()
        if id(n) in up:
            continue
        up.add(id(n))
        todo.extend(producer[i] for i in n.input if i in producer)
    return [n for n in graph.node if id(n) in down and id(n) in up]


def rewrite(model_dir: Path, output_dir: Path, version: str | None = None, confidence: bool = True,
            softmax: bool = True) -> dict:
    """Rewrite ``model_dir`` into ``output_dir`` (model.onnx + model.json with the new sha256)."""
    import onnx

    from .manifest import CONFIDENCE_OUTPUT, Manifest, sha256_of

    man = Manifest.read(model_dir / "model.json")
    model = onnx.load(str(model_dir / man.file))
    done: dict = {}
    if softmax:
        done["softmax_as_exp"] = softmax_as_exp(model)
    if confidence and man.confidence_output is None:
        add_confidence(model)
        man.confidence_output = dict(CONFIDENCE_OUTPUT)
        done["confidence"] = True
    onnx.checker.check_model(model)
    output_dir.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(output_dir / man.file))
    man.sha256 = sha256_of(output_dir / man.file)
    man.stage_graph = None  # only the full graph is rewritten: the folder runs it everywhere
    if version:
        man.version = version
    man.training = {**man.training, "graph_rewrites": {**man.training.get("graph_rewrites", {}), **done}}
    man.write(output_dir / "model.json")
    return done
