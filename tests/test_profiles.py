"""Quality profiles (dbstereo/runtime/profiles.py) through the real app and the real runtime:
each quality a route, the Open Inference Protocol, the client and ``dbstereo evaluate`` accept
runs that profile of the shipped model's pipeline, nothing else; what a model does not offer is
refused before any work."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import png_bytes, stereo_pair
from fastapi.testclient import TestClient

from dbstereo.manifest import Manifest
from dbstereo.runtime.executor import OnnxStereo
from service.app import create_app


@pytest.fixture(scope="module")
def pair():
    return stereo_pair(96, 160, shift=6, seed=3)


@pytest.fixture(scope="module")
def runtime(model_store):
    return OnnxStereo(model_store / "dbstereo-tiny", intra_threads=2)


def _post(client, left, right, **fields):
    files = {"left": ("l.png", png_bytes(left), "image/png"), "right": ("r.png", png_bytes(right), "image/png")}
    return client.post("/v1/disparity", files=files, data={"format": "npy", **fields})


def _npy(r) -> np.ndarray:
    import io

    return np.load(io.BytesIO(r.content))


def test_the_shipped_model_offers_three_profiles_that_give_three_answers(runtime, pair):
    assert set(runtime.profiles) == {"fast", "balanced", "best"}
    answers = {q: runtime.predict(*pair, quality=q) for q in runtime.profiles}
    assert answers["balanced"].shape == answers["fast"].shape == pair[0].shape[:2]
    assert np.isfinite(answers["fast"]).all()
    # Each profile is its own function: none of them is another under a second name.
    for a, b in (("fast", "balanced"), ("balanced", "best"), ("fast", "best")):
        assert np.abs(answers[a] - answers[b]).max() > 0.01, (a, b)
    # No quality is balanced, the pipeline as it ran before profiles.
    assert np.array_equal(runtime.predict(*pair), answers["balanced"])
    with pytest.raises(ValueError, match="offers quality"):
        runtime.predict(*pair, quality="turbo")


def test_each_quality_through_the_route_is_that_profile_of_the_runtime(client, runtime, pair):
    for quality in ("fast", "balanced", "best"):
        r = _post(client, *pair, quality=quality)
        assert r.status_code == 200, r.text
        assert r.headers["x-quality"] == quality
        got, want = _npy(r), runtime.predict(*pair, quality=quality)
        assert (np.abs(got - want) <= 0.01).mean() >= 0.995, quality
    r = _post(client, *pair)
    assert r.headers["x-quality"] == "balanced"
    assert np.allclose(_npy(r), runtime.predict(*pair), atol=0.01)


def test_an_unknown_quality_is_a_422_before_any_work(client, pair):
    r = _post(client, *pair, quality="turbo")
    assert r.status_code == 422
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["type"] == "/problems/invalid-parameter"


def test_the_catalogue_lists_each_profile_with_how_it_runs(client):
    doc = client.get("/v1/models").json()
    assert doc["default_quality"] == "balanced"
    tiny = next(m for m in doc["models"] if m["name"] == "dbstereo-tiny")
    assert set(tiny["profiles"]) == {"fast", "balanced", "best"}
    assert tiny["profiles"]["fast"]["network_resolution"] == "half"
    assert tiny["profiles"]["best"]["stage"] == "deep_stage"
    assert tiny["profiles"]["best"]["left_right"] is True and tiny["profiles"]["balanced"]["left_right"] is False
    assert {q: p["sgbm_fallback"] for q, p in tiny["profiles"].items()} == {"fast": False, "balanced": True, "best": True}
    assert all(p["description"] for p in tiny["profiles"].values())


def test_the_settings_default_quality_applies_where_a_request_names_none(settings_factory, runtime, pair):
    with TestClient(create_app(settings_factory(default_quality="fast"))) as c:
        r = _post(c, *pair)
        assert r.headers["x-quality"] == "fast"
        assert (np.abs(_npy(r) - runtime.predict(*pair, quality="fast")) <= 0.01).mean() >= 0.995
        assert _post(c, *pair, quality="balanced").headers["x-quality"] == "balanced"


def test_the_open_inference_protocol_takes_quality_as_a_parameter(client, runtime, pair):
    left, right = pair
    h, w = left.shape[:2]
    doc = {"inputs": [{"name": n, "datatype": "UINT8", "shape": [h, w, 3], "data": img.reshape(-1).tolist()}
                      for n, img in (("left", left), ("right", right))],
           "outputs": [{"name": "disparity"}], "parameters": {"quality": "fast"}}
    r = client.post("/v2/models/dbstereo-tiny/infer", json=doc)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["parameters"] == {"quality": "fast"}
    got = np.array(body["outputs"][0]["data"], np.float32).reshape(h, w)
    assert (np.abs(got - runtime.predict(left, right, quality="fast")) <= 0.01).mean() >= 0.995
    doc["parameters"] = {"quality": 3}
    r = client.post("/v2/models/dbstereo-tiny/infer", json=doc)
    assert r.status_code == 400 and "parameters.quality" in r.json()["error"]


@pytest.fixture(scope="module")
def store_without_best(model_store, tmp_path_factory):
    """The shipped folder with its best profile taken out of the manifest (as a folder exported
    with --deep-rounds 0 lists none)."""
    store = tmp_path_factory.mktemp("no-best")
    folder = store / "dbstereo-tiny"
    shutil.copytree(model_store / "dbstereo-tiny", folder)
    manifest = json.loads((folder / "model.json").read_text())
    del manifest["profiles"]["best"]
    (folder / "model.json").write_text(json.dumps(manifest))
    return store


def test_a_quality_the_model_does_not_offer_is_refused_on_every_route(settings_factory, store_without_best, pair):
    with TestClient(create_app(settings_factory(model_store=store_without_best, default_quality="best"))) as c:
        r = _post(c, *pair, quality="best")
        assert r.status_code == 422
        assert r.json()["type"] == "/problems/quality-unavailable"
        assert "balanced" in r.json()["detail"] and "fast" in r.json()["detail"]
        # A default quality the model lacks falls back to balanced (GET /v1/models says which it has).
        assert _post(c, *pair).headers["x-quality"] == "balanced"
        h, w = pair[0].shape[:2]
        doc = {"inputs": [{"name": n, "datatype": "UINT8", "shape": [h, w, 3], "data": img.reshape(-1).tolist()}
                          for n, img in (("left", pair[0]), ("right", pair[1]))], "parameters": {"quality": "best"}}
        r = c.post("/v2/models/dbstereo-tiny/infer", json=doc)
        assert r.status_code == 422 and "offers quality" in r.json()["error"]


def test_a_manifest_whose_profile_names_a_missing_block_is_refused_at_load(model_store, tmp_path):
    folder = tmp_path / "m"
    shutil.copytree(model_store / "dbstereo-tiny", folder)
    doc = json.loads((folder / "model.json").read_text())
    doc["pipeline"]["deep_stage"] = None
    (folder / "model.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="deep_stage"):
        OnnxStereo(folder)
    doc = json.loads((model_store / "dbstereo-tiny" / "model.json").read_text())
    doc["profiles"]["turbo"] = doc["profiles"]["fast"]
    with pytest.raises(ValueError, match="qualities"):
        Manifest.model_validate(doc)


def test_evaluate_records_a_profile_under_that_profile_in_the_card(model_store, tmp_path):
    from dbstereo.cli import main

    folder = tmp_path / "m"
    shutil.copytree(model_store / "dbstereo-tiny", folder)
    before = Manifest.read(folder / "model.json")
    assert main(["evaluate", "--model", str(folder), "--data", "synthetic", "--count", "2", "--height", "64",
                 "--width", "256", "--quality", "fast", "--baseline", "sgbm-192", "--threads", "2", "--card"]) == 0
    after = Manifest.read(folder / "model.json")
    assert after.metrics == before.metrics  # balanced's card untouched
    (key, entry), = [(k, v) for k, v in after.profiles["fast"].metrics.items()
                     if k not in before.profiles["fast"].metrics]
    assert key == "synthetic-test-64x256 (sgbm-192)"
    assert "--quality fast" in entry["command"] and entry["sgbm_range"] == "192 disparities"
    assert "fast" in entry["model"]["name"]
