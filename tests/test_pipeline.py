"""The typed pipeline (dbstereo/runtime/pipeline.py, executor.py): the manifest's named steps,
the implementation each provider runs, the same answer on every provider, older folders."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import ROOT
from pydantic import ValidationError

from dbstereo.config import GUIDED_MATCHING
from dbstereo.manifest import Manifest
from dbstereo.realval import real_pairs, rig_folder
from dbstereo.runtime.executor import OnnxStereo, StereoRuntime, plan
from dbstereo.runtime.pipeline import Pipeline, Step

SHIPPED = sorted(p for p in (ROOT / "model_store").iterdir() if (p / "model.json").exists())
TINY = ROOT / "model_store" / "dbstereo-tiny"
RIG = rig_folder()


@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_folders_have_both_implementations_of_every_block(folder):
    pipe = Manifest.read(folder / "model.json").pipeline
    assert pipe is not None, f"{folder.name}: no pipeline in its manifest (dbstereo export-pipeline)"
    assert set(pipe.network.implementations()) == {"native", "graph"}
    assert pipe.stage is not None and set(pipe.stage.implementations()) == {"native", "graph"}
    assert pipe.half_stage is not None and set(pipe.half_stage.implementations()) == {"native", "graph"}
    assert pipe.half_stage.native[0].params["rounds"] < pipe.stage.native[0].params["rounds"]
    assert pipe.deep_stage is not None and set(pipe.deep_stage.implementations()) == {"native", "graph"}
    assert pipe.deep_stage.native[0].params["rounds"] > pipe.stage.native[0].params["rounds"]
    # The median ends every stage's answer, the wide-range pass's half answer's too
    # (runtime/median_filter.py).
    config = Manifest.read(folder / "model.json").config
    assert config["guided_median_passes"] == GUIDED_MATCHING["guided_median_passes"] > 0
    assert [b.native[0].params["median_passes"] for b in (pipe.stage, pipe.deep_stage, pipe.half_stage)] == [
        config["guided_median_passes"]] * 3
    # So do the flat pixels' half-resolution medians and the weighted medians, every stage
    # searches as far, and every stage's cost is half census.
    for key, param in (("guided_flat_median_passes", "flat_median_passes"), ("search_radius", "radius"),
                       ("guided_weighted_median_passes", "weighted_median_passes"),
                       ("guided_census_weight", "census_weight")):
        assert config[key] == GUIDED_MATCHING[key] > 0
        assert [b.native[0].params[param] for b in (pipe.stage, pipe.deep_stage, pipe.half_stage)] == [config[key]] * 3
    assert [s.name for s in pipe.network.native or []] == ["features", "cost_volume", "aggregation", "regression",
                                                           "upsampler"]


def test_each_provider_runs_the_stage_natively_and_gpus_the_network_graph():
    pipe = Manifest.read(TINY / "model.json").resolved_pipeline()
    native = {"stage": "native", "half_stage": "native", "deep_stage": "native"}
    assert plan(pipe, None) == {"network": "native", **native}
    assert plan(pipe, ["CPUExecutionProvider"]) == {"network": "native", **native}
    assert plan(pipe, ["CUDAExecutionProvider", "CPUExecutionProvider"]) == {"network": "graph", **native}
    assert plan(pipe, [("TensorrtExecutionProvider", {}), "CPUExecutionProvider"])["network"] == "graph"
    assert plan(pipe, None, native=False) == {"network": "graph", "stage": "graph", "half_stage": "graph",
                                              "deep_stage": "graph"}


@pytest.mark.slow
@pytest.mark.skipif(RIG is None, reason="OpenCV's stereo sample is not installed (opencv-doc)")
@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_the_gpu_providers_function_is_the_cpus_on_real_pairs(folder):
    """What GPU providers run (the network as one graph, then the same merge and native stage),
    run here on the CPU provider, against the CPU's native steps: on every rectified rig pair
    and Middlebury pair, at most 0.5 % of pixels differ by more than 0.5 px."""
    cpu = OnnxStereo(folder, intra_threads=2)
    gpu = OnnxStereo(folder, intra_threads=2, implementations=plan(cpu.pipeline, ["CUDAExecutionProvider"]))
    stages = {"stage": "native", "half_stage": "native", "deep_stage": "native"}
    assert cpu.implementations == {"network": "native", **stages}
    assert gpu.implementations == {"network": "graph", **stages}
    worst = []
    for _, left, right in real_pairs():
        a, ca = cpu.predict_all(left, right)
        b, cb = gpu.predict_all(left, right)
        worst.append(float((np.abs(a - b) > 0.5).mean() * 100))
    assert max(worst) <= 0.5, worst


@pytest.mark.parametrize("block", ["stage", "half_stage", "deep_stage"])
def test_the_graph_stage_is_the_native_one_on_the_same_input(block):
    """Each stage block's two implementations on one network answer (one pass): everything but
    near-tie flips agrees to float rounding. The flips move at most 0.25 % of pixels by more
    than 0.5 px; the median that ends the stage passes a flip's neighbours another order
    statistic of their window, so more pixels (at most 1.5 %) move by more than 0.01 px
    (tiny 3.6.0 on these pairs: stage 0.56 % and 0.10 %, deep_stage 1.14 % and 0.20 %; without
    the median 0.30 % and 0.09 %, 0.48 % and 0.20 %)."""
    from conftest import stereo_pair

    from dbstereo.data.datasets import SyntheticSplit
    from dbstereo.runtime.views import prepare_views

    native = StereoRuntime(TINY, intra_threads=2, wide_range=False)
    graph = StereoRuntime(TINY, intra_threads=2, wide_range=False, implementations={block: "graph"})
    ds = SyntheticSplit("test", 2, 192, 384)
    flips = jumps = total = 0
    for left, right in [(ds[i]["left"], ds[i]["right"]) for i in range(2)] + [stereo_pair(96, 160, shift=9, seed=3)]:
        lt, rt, (h, w) = prepare_views(left, right, 32)
        disp = native.network(lt[None], rt[None])[0]
        a = native.refine(disp, lt[None], rt[None], block=block)[0, :h, :w]
        b = graph.refine(disp, lt[None], rt[None], block=block)[0, :h, :w]
        diff = np.abs(a - b)
        assert np.median(diff) < 1e-4
        flips += int((diff > 0.01).sum())
        jumps += int((diff > 0.5).sum())
        total += diff.size
    assert flips / total <= 0.015 and jumps / total <= 0.0025, (flips / total, jumps / total)


def test_a_folder_written_before_pipelines_still_runs_the_same(tmp_path):
    """A manifest with the older free-form ``stage_graph`` entry (no pipeline): its pipeline is
    derived (stage-free graphs, native parts, native stage; the stage on the wide-range pass
    too, as before half_stage blocks) and gives the shipped answer of one pass."""
    old = tmp_path / "old"
    shutil.copytree(TINY, old)
    man = json.loads((old / "model.json").read_text())
    net = {s["name"]: s for s in man["pipeline"]["network"]["native"]}
    man["stage_graph"] = {
        "file": net["features"]["graph"], "sha256": net["features"]["sha256"], "stage": "guided",
        "outputs": list(net["features"]["outputs"]),
        "cost_volume": {"groups": net["cost_volume"]["params"]["groups"],
                        "candidates": net["cost_volume"]["params"]["candidates"]},
        "aggregation": {"file": net["aggregation"]["graph"], "sha256": net["aggregation"]["sha256"],
                        "inputs": list(net["aggregation"]["inputs"]), "outputs": list(net["aggregation"]["outputs"])},
        "regression": {"radius": net["regression"]["params"]["radius"]}}
    del man["pipeline"], man["profiles"]
    (old / "model.json").write_text(json.dumps(man))
    derived = OnnxStereo(old, intra_threads=2, wide_range=False)
    assert derived.implementations == {"network": "native", "stage": "native"}
    from conftest import stereo_pair

    left, right = stereo_pair(96, 160, shift=9, seed=5)
    shipped = OnnxStereo(TINY, intra_threads=2, wide_range=False)
    np.testing.assert_array_equal(derived.predict(left, right), shipped.predict(left, right))


def test_steps_that_do_not_connect_are_refused_at_load():
    step = {"name": "net", "graph": "model.onnx", "sha256": "0" * 64, "inputs": {"left": "left", "right": "right"},
            "outputs": {"disparity": "disparity"}}
    Pipeline.model_validate({"network": {"graph": [step]}})
    with pytest.raises(ValidationError, match="reads"):
        Pipeline.model_validate({"network": {"graph": [{**step, "inputs": {"left": "left", "right": "volume"}}]}})
    with pytest.raises(ValidationError, match="no disparity"):
        Pipeline.model_validate({"network": {"graph": [{**step, "outputs": {"disparity": "other"}}]}})
    with pytest.raises(ValidationError, match="exactly one"):
        Step(name="x", graph="a.onnx", sha256="0" * 64, native="cost_volume", inputs={}, outputs={})
    with pytest.raises(ValidationError, match="no implementation"):
        Pipeline.model_validate({"network": {}})


def test_a_damaged_or_miswired_folder_is_refused(tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(TINY, bad)
    stage_file = next(s.graph for s in Manifest.read(bad / "model.json").pipeline.stage.graph)
    (bad / stage_file).write_bytes(b"not a graph")
    with pytest.raises(ValueError, match="sha256"):
        StereoRuntime(bad)  # a graph the CPU would not even run is still checked
    shutil.rmtree(bad)
    shutil.copytree(TINY, bad)
    man = json.loads((bad / "model.json").read_text())
    man["pipeline"]["network"]["native"][1]["native"] = "no_such_kernel"
    (bad / "model.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="no native implementation"):
        StereoRuntime(bad)
    shutil.rmtree(bad)
    shutil.copytree(TINY, bad)
    man = json.loads((bad / "model.json").read_text())
    man["pipeline"]["stage"]["native"][0]["params"]["prior_wieght"] = 0.001  # a misspelt setting
    (bad / "model.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match=r"unknown \['prior_wieght'\]"):
        StereoRuntime(bad, native=True)  # refused at load, not run with the setting left out


def test_the_network_view_sigma_smooths_the_views_of_the_networks_working_resolution_pass_only(tmp_path):
    """``network_view_sigma`` smooths what the network's pass at the working resolution sees,
    and nothing else: the stage still matches on the views as they are, and the ``fast``
    profile's half-resolution pass (2x2 means) is the unsmoothed folder's."""
    from dbstereo.data.datasets import SyntheticSplit
    from dbstereo.runtime.view_smoothing import smooth_batch
    from dbstereo.runtime.views import prepare_views

    smoothed, one_phase = tmp_path / "smoothed", tmp_path / "one-phase"
    for folder, sigma in ((smoothed, 0.6), (one_phase, None)):
        shutil.copytree(TINY, folder)
        man = json.loads((folder / "model.json").read_text())
        man["network_phases"] = 1  # the network block alone, as the by-hand answer below calls it
        if sigma is not None:
            man["network_view_sigma"] = sigma
        (folder / "model.json").write_text(json.dumps(man))
    with pytest.raises(ValidationError, match="network_view_sigma"):
        Manifest.model_validate({**man, "network_view_sigma": -0.5})
    plain, smooth = (StereoRuntime(f, intra_threads=2, wide_range=False) for f in (one_phase, smoothed))
    sample = SyntheticSplit("test", 1, 192, 384)[0]
    lt, rt, (h, w) = prepare_views(sample["left"], sample["right"], 32)
    lt, rt = lt[None], rt[None]
    got = smooth.run(lt, rt)[0]
    by_hand = plain.refine(plain.network(smooth_batch(lt, 0.6), smooth_batch(rt, 0.6))[0], lt, rt)
    np.testing.assert_allclose(got, by_hand, atol=1e-4)
    unsmoothed = plain.run(lt, rt)[0]
    assert np.abs(got - unsmoothed)[0, :h, :w].max() > 0.5  # the setting is not a no-op
    np.testing.assert_array_equal(smooth.run(lt, rt, quality="fast")[0], plain.run(lt, rt, quality="fast")[0])
