"""The network at two phases of its grid (runtime/grid_phases.py, the manifest's
``network_phases``): what the runtime runs, batches, profiles, and the folders it refuses."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import ROOT
from pydantic import ValidationError

from dbstereo.data.datasets import SyntheticSplit
from dbstereo.manifest import Manifest
from dbstereo.runtime.executor import StereoRuntime
from dbstereo.runtime.grid_phases import (
    AGREE_PX,
    CONFIDENCE_BAND,
    PHASE_SHIFT,
    SPLIT_PX,
    merge_phases,
    moved,
    moved_back,
)
from dbstereo.runtime.views import prepare_views

TINY = ROOT / "model_store" / "dbstereo-tiny"


def with_phases(tmp_path, phases: int):
    folder = tmp_path / f"phases-{phases}"
    shutil.copytree(TINY, folder)
    man = json.loads((folder / "model.json").read_text())
    man["network_phases"] = phases
    (folder / "model.json").write_text(json.dumps(man))
    return folder


def views(index: int = 0):
    sample = SyntheticSplit("test", index + 1, 192, 384)[index]
    lt, rt, _ = prepare_views(sample["left"], sample["right"], 32)
    return lt[None], rt[None]


def test_moved_back_undoes_moved_inside_the_frame():
    x = np.random.default_rng(0).normal(size=(2, 3, 12, 16)).astype(np.float32)
    dy, dx = PHASE_SHIFT
    m = moved(x, dy, dx)
    np.testing.assert_array_equal(m[..., dy:, dx:], x[..., :-dy, :-dx])
    np.testing.assert_array_equal(m[..., :dy, dx:], np.repeat(x[..., :1, :-dx], dy, axis=-2))  # replicated
    np.testing.assert_array_equal(moved_back(m, dy, dx)[..., :-dy, :-dx], x[..., :-dy, :-dx])


def test_two_phases_are_both_answers_merged_by_confidence_then_the_stage(tmp_path):
    """The runtime's answer at two phases is the network on the views and on the views moved by
    half a grid cell, the second moved back; their mean where they agree, the more confident
    answer where they split, linear ramps between; then the same stage. Written out here by
    hand."""
    plain = StereoRuntime(with_phases(tmp_path, 1), intra_threads=2, wide_range=False)
    two = StereoRuntime(with_phases(tmp_path, 2), intra_threads=2, wide_range=False)
    lt, rt = views()
    dy, dx = PHASE_SHIFT
    sl, sr = plain.network_views(lt, rt)  # the folder's network_view_sigma, before the phases
    d1, c1 = plain.network(sl, sr)
    d2, c2 = (moved_back(o, dy, dx) for o in plain.network(moved(sl, dy, dx), moved(sr, dy, dx)))
    split = np.clip((np.abs(d1 - d2) - AGREE_PX) / (SPLIT_PX - AGREE_PX), 0, 1)
    first = np.clip((c1 - c2) / CONFIDENCE_BAND + 0.5, 0, 1)
    w = (1 - split) * 0.5 + split * first
    assert 0.02 < (split == 1).mean() < 0.5 and (split == 0).mean() > 0.3  # both rules are exercised
    assert 0.1 < (first[split == 1] == 1).mean() < 0.9
    got_disp, got_conf = two.run(lt, rt)
    np.testing.assert_allclose(got_conf, w * c1 + (1 - w) * c2, atol=1e-5)
    np.testing.assert_allclose(got_disp, plain.refine((w * d1 + (1 - w) * d2).astype(np.float32), lt, rt), atol=1e-3)
    assert np.abs(got_disp - plain.run(lt, rt)[0]).max() > 0.5  # not a no-op


def test_the_merge_moves_by_no_more_than_its_inputs_near_its_switches():
    """Continuous: inputs 1e-4 apart (two implementations of the network) move the answer by at
    most the perturbation times the ramps' slopes and the phases' split (here 8 px: under
    0.1 px), where a hard switch at equal confidences would jump by the whole 8 px."""
    rng = np.random.default_rng(1)
    d1 = rng.uniform(0, 50, (1, 64, 64)).astype(np.float32)
    d2 = d1 + rng.choice([0.5, 1.0, 1.5, 8.0], d1.shape).astype(np.float32)
    c1 = rng.uniform(0.2, 0.9, d1.shape).astype(np.float32)
    c2 = (c1 + rng.choice([-0.05, 0.0, 0.05], d1.shape)).astype(np.float32)
    a = merge_phases([d1, c1], [d2, c2])[0]
    e = np.float32(1e-4)
    b = merge_phases([d1 + e, c1 - e], [d2 - e, c2 + e])[0]
    bound = 2 * e * 8.0 * (1 / CONFIDENCE_BAND + 1 / (SPLIT_PX - AGREE_PX)) + 2 * e
    assert np.abs(a - b).max() <= bound < 0.1


def test_two_phases_answer_a_batch_as_they_answer_each_pair(tmp_path):
    two = StereoRuntime(with_phases(tmp_path, 2), intra_threads=2, wide_range=False)
    (l0, r0), (l1, r1) = views(0), views(1)
    batch = two.network(np.concatenate([l0, l1]), np.concatenate([r0, r1]), phases=2)
    for i, (lt, rt) in enumerate(((l0, r0), (l1, r1))):
        for got, alone in zip(batch, two.network(lt, rt, phases=2), strict=True):
            np.testing.assert_allclose(got[i], alone[0], atol=1e-5)


def test_a_profile_runs_its_own_phases_and_fast_runs_one(tmp_path):
    """``fast`` is the profile for time: one phase whatever the manifest says; the others run
    the manifest's."""
    two = StereoRuntime(with_phases(tmp_path, 2), intra_threads=2, wide_range=False)
    plain = StereoRuntime(with_phases(tmp_path, 1), intra_threads=2, wide_range=False)
    assert two.profiles["fast"].network_phases == 1
    assert [two.phases_for(two.profile(q)) for q in ("fast", "balanced", "best")] == [1, 2, 2]
    lt, rt = views()
    np.testing.assert_array_equal(two.run(lt, rt, quality="fast")[0], plain.run(lt, rt, quality="fast")[0])


def test_a_folder_asking_for_phases_it_cannot_merge_is_refused():
    man = json.loads((TINY / "model.json").read_text())
    for bad in (0, 3):
        with pytest.raises(ValidationError, match="network_phases"):
            Manifest.model_validate({**man, "network_phases": bad})
    with pytest.raises(ValidationError, match="no confidence output"):
        Manifest.model_validate({**man, "network_phases": 2, "confidence_output": None})
    profiles = {**man["profiles"], "best": {**man["profiles"]["best"], "network_phases": 2}}
    with pytest.raises(ValidationError, match="no confidence output"):
        Manifest.model_validate({**man, "profiles": profiles, "confidence_output": None})
    assert Manifest.model_validate({k: v for k, v in man.items() if k != "network_phases"}).network_phases == 1
