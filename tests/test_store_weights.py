"""The shipped models' PyTorch weights (model_store/NAME/weights.pt): they compute the shipped
graph, and ``dbstereo export --from-store`` rebuilds it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest
import torch
from conftest import ROOT, one_phase_runner

from dbstereo.data.datasets import SyntheticSplit
from dbstereo.runtime.executor import OnnxStereo
from dbstereo.training.store_weights import load_store_weights, weights_from_onnx

SHIPPED = sorted(p for p in (ROOT / "model_store").iterdir() if (p / "model.json").exists())


def _pair(i: int = 0, h: int = 128, w: int = 256):
    s = SyntheticSplit("test", i + 1, h, w)[i]
    return s["left"], s["right"]


def _torch_predict(model, left, right):
    to_t = lambda a: torch.from_numpy(a).permute(2, 0, 1).float()[None] / 255  # noqa: E731
    with torch.no_grad():
        out = model(to_t(left), to_t(right))
    return out["disp_final"][0].numpy(), out["confidence"][0].numpy()


def _same_function(disp, conf, want, want_conf) -> None:
    """PyTorch and onnxruntime round differently (~1e-5 px); the full-resolution stage's argmin
    turns that into jumps at a few near-tie pixels, which its propagation spreads a little.
    Other weights would differ almost everywhere."""
    diff = np.abs(disp - want)
    assert np.median(diff) < 1e-4
    assert (diff > 0.01).mean() <= 0.02
    assert np.abs(conf - want_conf).max() < 1e-3


@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_model_carries_weights_that_compute_its_graph(folder):
    assert (folder / "weights.pt").exists(), f"{folder.name} ships no weights.pt"
    torch.set_num_threads(2)
    model = load_store_weights(folder)
    left, right = _pair()
    disp, conf = _torch_predict(model, left, right)
    want, want_conf = one_phase_runner(folder).predict_all(left, right)
    _same_function(disp, conf, want, want_conf)


def test_weights_recovered_from_a_graph_compute_that_graph():
    folder = ROOT / "model_store" / "dbstereo-tiny"
    torch.set_num_threads(2)
    model = weights_from_onnx(folder)
    left, right = _pair(1)
    disp, conf = _torch_predict(model, left, right)
    want, want_conf = one_phase_runner(folder).predict_all(left, right)
    _same_function(disp, conf, want, want_conf)


@pytest.mark.slow
def test_export_from_store_rebuilds_the_shipped_graph(tmp_path):
    folder = ROOT / "model_store" / "dbstereo-tiny"
    out = tmp_path / "rebuilt"
    r = subprocess.run([sys.executable, "-m", "dbstereo.cli", "export", "--from-store", str(folder), "--out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    shipped, rebuilt = json.loads((folder / "model.json").read_text()), json.loads((out / "model.json").read_text())
    for key in ("name", "version", "config", "parameters", "inputs", "training"):
        assert rebuilt[key] == shipped[key], key
    a, b = OnnxStereo(folder, intra_threads=2, wide_range=False), OnnxStereo(out, intra_threads=2, wide_range=False)
    for i in range(2):
        left, right = _pair(i, 192, 384)
        (da, ca), (db, cb) = a.predict_all(left, right), b.predict_all(left, right)
        assert (np.abs(da - db) > 0.01).mean() <= 0.001
        assert np.abs(ca - cb).max() < 1e-4
    # The stage graphs (GPU providers, hosts without numba) are written without the optimizer's
    # rewrite rules (export.fold_without_rewrites); the runtime above ran the native stage, so run
    # each graph itself against the shipped one on a real-sized pair.
    left, right = _pair(0, 192, 384)
    views = {k: (v.transpose(2, 0, 1)[None] / np.float32(255)).astype(np.float32) for k, v in
             (("left", left), ("right", right))}
    feed = {**views, "disparity": np.random.default_rng(0).uniform(5, 40, (1, 192, 384)).astype(np.float32)}
    stage_files = sorted(p.name for p in folder.glob("model.stage*.onnx"))
    assert stage_files and sorted(p.name for p in out.glob("model.stage*.onnx")) == stage_files
    for name in stage_files:
        want, got = (ort.InferenceSession(str(d / name), providers=["CPUExecutionProvider"]).run(None, feed)[0]
                     for d in (folder, out))
        assert np.abs(want - got).max() < 1e-4, name


def test_a_weighted_average_of_two_checkpoints_lies_between_them(tmp_path):
    """``python -m bench.choose_graph --average A B --weights 0.3 0.7``: the soups shipped since
    s 2.7.0 are points on the line between two fine-tuning ends; integer buffers come from the last."""
    from bench.choose_graph import average

    torch.manual_seed(0)
    a = {"model": {"w": torch.randn(3, 4), "n": torch.tensor(5)}, "config": {"name": "a"}}
    b = {"model": {"w": torch.randn(3, 4), "n": torch.tensor(9)}, "config": {"name": "b"},
         "optimizer": {"state": 1}}
    torch.save(a, tmp_path / "a.pt")
    torch.save(b, tmp_path / "b.pt")
    average([tmp_path / "a.pt", tmp_path / "b.pt"], tmp_path / "soup.pt", [3.0, 7.0])
    soup = torch.load(tmp_path / "soup.pt", weights_only=False)
    torch.testing.assert_close(soup["model"]["w"], 0.3 * a["model"]["w"] + 0.7 * b["model"]["w"])
    assert int(soup["model"]["n"]) == 9 and soup["config"] == {"name": "b"} and "optimizer" not in soup
    with pytest.raises(SystemExit):
        average([tmp_path / "a.pt", tmp_path / "b.pt"], tmp_path / "bad.pt", [1.0])


def test_weights_saved_into_a_folder_carry_the_trunks_blur_into_its_card(tmp_path):
    """The trunk's blur has no weights: ``save_store_weights`` writes the model's
    ``backbone_antialias`` into the folder's card, whose config an export and
    ``load_store_weights`` build, and leaves the rest of the card as it was."""
    import shutil

    from dbstereo.manifest import Manifest
    from dbstereo.net.efficientnet_lite import Blur
    from dbstereo.net.model import DBStereo
    from dbstereo.training.store_weights import save_store_weights

    folder = tmp_path / "tiny"
    folder.mkdir()
    for name in ("model.json", "weights.pt"):
        shutil.copy(ROOT / "model_store" / "dbstereo-tiny" / name, folder / name)
    plain = load_store_weights(folder)
    blurred = DBStereo(plain.cfg.with_overrides(backbone_antialias=(8, 16)))
    blurred.load_state_dict(plain.state_dict())
    before = Manifest.read(folder / "model.json")
    save_store_weights(blurred, folder, "test")
    after = Manifest.read(folder / "model.json")
    assert after.config["backbone_antialias"] == [8, 16]
    assert {k: v for k, v in after.config.items() if k != "backbone_antialias"} == \
        {k: v for k, v in before.config.items() if k != "backbone_antialias"}
    assert after.model_dump(exclude={"config"}) == before.model_dump(exclude={"config"})
    assert sum(isinstance(m, Blur) for m in load_store_weights(folder).modules()) == 2
    save_store_weights(plain, folder, "test")
    assert Manifest.read(folder / "model.json").config["backbone_antialias"] == []
