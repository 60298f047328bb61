"""dbstereo rewrite-onnx on the shipped models, through onnxruntime: exp/sum softmaxes and the grafted
confidence change nothing the graph computed, and the graft reproduces what the PyTorch export of
the confidence gives."""

import shutil

import numpy as np
import onnx
import pytest
from conftest import ROOT, stereo_pair, strip_confidence

from dbstereo.graph_rewrite import gather_indices_int32, rewrite, softmax_as_exp
from dbstereo.manifest import Manifest
from dbstereo.onnx_runner import OnnxStereo

STORE = ROOT / "model_store"


@pytest.fixture(scope="module")
def pair():
    return stereo_pair(96, 160, shift=6)


def test_grafted_confidence_equals_the_exported_one(tmp_path, pair):
    """Strip the confidence output from the shipped tiny, graft it back, compare."""
    src = STORE / "dbstereo-tiny"
    stripped = strip_confidence(src, tmp_path / "stripped")
    done = rewrite(stripped, tmp_path / "grafted")
    assert done["confidence"] is True
    left, right = pair
    d0, c0 = OnnxStereo(src, native=False).predict_all(left, right)
    d1, c1 = OnnxStereo(tmp_path / "grafted").predict_all(left, right)
    np.testing.assert_array_equal(d1, d0)
    assert c0.std() > 1e-3
    np.testing.assert_allclose(c1, c0, atol=1e-6)


def test_softmax_rewrite_keeps_the_disparity(tmp_path, pair):
    """On a graph with Softmax nodes over the channel axis (built here), exp/sum gives the same."""
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 9, 4, 5])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 9, 4, 5])
    graph = helper.make_graph([helper.make_node("Softmax", ["x"], ["y"], axis=1)], "g", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    before = onnx.ModelProto()
    before.CopyFrom(model)
    assert softmax_as_exp(model) == 1
    assert "Softmax" not in {n.op_type for n in model.graph.node}
    import onnxruntime as ort

    v = np.random.default_rng(0).normal(0, 4, (1, 9, 4, 5)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": v})[0]
    np.testing.assert_allclose(run(model), run(before), atol=1e-6)


@pytest.mark.parametrize("name", sorted(p.name for p in STORE.iterdir() if (p / "model.json").exists()))
def test_shipped_models_need_no_rewrite(tmp_path, pair, name):
    """Every shipped graph already has exp/sum softmaxes and its confidence output: rewriting it
    changes nothing it computes."""
    man = Manifest.read(STORE / name / "model.json")
    assert man.confidence_output is not None
    shutil.copytree(STORE / name, tmp_path / "m")
    done = rewrite(tmp_path / "m", tmp_path / "again")
    assert done == {"softmax_as_exp": 0}
    left, right = pair
    d0, c0 = OnnxStereo(STORE / name, native=False).predict_all(left, right)
    d1, c1 = OnnxStereo(tmp_path / "again").predict_all(left, right)
    np.testing.assert_array_equal(d0, d1)
    np.testing.assert_array_equal(c0, c1)


def test_gather_indices_become_int32_only_where_every_consumer_is_a_gather_index():
    """A Cast to int64 that only feeds GatherElements indices becomes int32, same output; one that
    also feeds another op stays int64."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    data = helper.make_tensor_value_info("data", TensorProto.FLOAT, [2, 7])
    pos = helper.make_tensor_value_info("pos", TensorProto.FLOAT, [2, 5])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 5])
    z = helper.make_tensor_value_info("z", TensorProto.INT64, [2, 5])
    nodes = [helper.make_node("Cast", ["pos"], ["i"], to=TensorProto.INT64),
             helper.make_node("GatherElements", ["data", "i"], ["g1"], axis=1),
             helper.make_node("GatherElements", ["data", "i"], ["g2"], axis=1),
             helper.make_node("Add", ["g1", "g2"], ["y"]),
             helper.make_node("Cast", ["pos"], ["j"], to=TensorProto.INT64),
             helper.make_node("GatherElements", ["data", "j"], ["g3"], axis=1),
             helper.make_node("Neg", ["j"], ["z"])]
    model = helper.make_model(helper.make_graph(nodes, "g", [data, pos], [y, z]),
                              opset_imports=[helper.make_opsetid("", 18)])
    before = onnx.ModelProto()
    before.CopyFrom(model)
    assert gather_indices_int32(model) == 1
    to = {n.output[0]: n.attribute[0].i for n in model.graph.node if n.op_type == "Cast"}
    assert to == {"i": TensorProto.INT32, "j": TensorProto.INT64}
    onnx.checker.check_model(model, full_check=True)
    rng = np.random.default_rng(0)
    feed = {"data": rng.random((2, 7), dtype=np.float32), "pos": rng.uniform(0, 6.9, (2, 5)).astype(np.float32)}
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, feed)  # noqa: E731
    for got, want in zip(run(model), run(before), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("name", sorted(p.name for p in STORE.iterdir() if (p / "model.json").exists()))
def test_shipped_models_gather_with_int32_indices(name):
    """The full-resolution warps' GatherElements take int32 indices in every shipped graph (the
    others take an ArgMin's int64 as it comes), and nothing is left for the export's rewrite."""
    model = onnx.load(str(STORE / name / "model.onnx"))
    producer = {o: n for n in model.graph.node for o in n.output}
    index_ops = [producer[n.input[1]] for n in model.graph.node if n.op_type == "GatherElements"]
    casts = [c for c in index_ops if c.op_type == "Cast"]
    assert len(casts) == 5  # (values, steps) x two propagation rounds, and the search's taps
    assert all(c.attribute[0].i == onnx.TensorProto.INT32 for c in casts)
    assert {c.op_type for c in index_ops} == {"Cast", "ArgMin"}
    assert gather_indices_int32(model) == 0
