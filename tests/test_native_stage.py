"""The native implementations (dbstereo/runtime/: the cost volume, the regression, the context
upsampler, the kernels' cache) against the network's PyTorch reference (the stage's two
implementations are held together in test_pipeline.py)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from conftest import ROOT, stereo_pair

from dbstereo.data.datasets import SyntheticSplit
from dbstereo.manifest import Manifest
from dbstereo.runtime.executor import StereoRuntime
from dbstereo.runtime.views import prepare_views

SHIPPED = sorted(p for p in (ROOT / "model_store").iterdir() if (p / "model.json").exists())


def _pairs():
    ds = SyntheticSplit("test", 2, 192, 384)
    return [(ds[i]["left"], ds[i]["right"]) for i in range(2)] + [stereo_pair(96, 160, shift=9, seed=3)]


@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_the_native_upsampler_reproduces_the_networks_context_upsampling(folder):
    """The shipped stage-free network is two graphs with the cost volume natively between them
    (runtime/cost_volume.py), and ends with the 1/4 logits, regressed natively
    (runtime/regression.py), and the context upsampler's learned parts, combined natively
    (runtime/context_upsampler.py): the runtime's network answer, disparity and confidence, is
    the PyTorch network's (the folder's weights.pt, no full-resolution stage)."""
    import torch

    from dbstereo.net.export import with_stage_settings
    from dbstereo.runtime.regression import AGGREGATION_OUTPUTS
    from dbstereo.training.checkpoints import load_model_from_checkpoint

    man = Manifest.read(folder / "model.json")
    runtime = StereoRuntime(folder, intra_threads=2)
    steps = {s.name: s for s, _ in runtime.blocks["network"]}
    assert runtime.implementations["network"] == "native"
    assert list(steps["aggregation"].outputs) == list(AGGREGATION_OUTPUTS)
    assert {steps[n].native for n in ("cost_volume", "regression", "upsampler")} == {
        "cost_volume", "windowed_regression", "context_upsampler"}
    model = with_stage_settings(load_model_from_checkpoint(str(folder / "weights.pt")), search_radius=0,
                                propagation_steps=()).eval()
    for left, right in _pairs():
        lt, rt, (h, w) = prepare_views(left, right, man.divisor)
        disp, conf = runtime.network(lt[None], rt[None])
        with torch.no_grad():
            ref = model(torch.from_numpy(lt[None]), torch.from_numpy(rt[None]))
        for ours, theirs in ((disp, ref["disp_final"]), (conf, ref["confidence"])):
            diff = np.abs(ours[0, :h, :w] - theirs.numpy()[0, :h, :w])
            assert np.median(diff) < 1e-4 and diff.max() < 0.05, (float(np.median(diff)), float(diff.max()))


@pytest.mark.parametrize(("channels", "groups", "candidates", "width"), [(32, 4, 48, 40), (48, 8, 48, 61), (8, 2, 12, 7)])
def test_the_native_cost_volume_is_the_networks(channels, groups, candidates, width):
    """runtime/cost_volume.py against net/cost_volume.py's group-wise correlation, zero padding
    where x - d < 0 included (a width below the candidate count too)."""
    import torch

    from dbstereo.net.cost_volume import groupwise_correlation
    from dbstereo.runtime.cost_volume import CostVolume

    rng = np.random.default_rng(channels)
    left, right = (rng.standard_normal((2, channels, 5, width)).astype(np.float32) for _ in range(2))
    ours = CostVolume(groups, candidates)(left, right)
    theirs = groupwise_correlation(torch.from_numpy(left), torch.from_numpy(right), groups, candidates).numpy()
    assert ours.shape == theirs.shape == (2, groups, candidates, 5, width)
    np.testing.assert_allclose(ours, theirs, atol=2e-6)
    with pytest.raises(ValueError):
        CostVolume(5, candidates)(left, right)  # 5 divides none of the channel counts


def test_the_native_regression_is_the_networks():
    """runtime/regression.py against net/regression.py's windowed_regression: sharp, flat and
    two-peaked distributions, a peak at either end of the range (its window cut short), ties
    (the first maximum wins, as ArgMax)."""
    import torch

    from dbstereo.net.regression import windowed_regression
    from dbstereo.runtime.regression import WindowedRegression

    rng = np.random.default_rng(4)
    logits = (rng.standard_normal((2, 48, 6, 33)) * 4).astype(np.float32)
    logits[0, :, 0] = 0.0                    # flat: every candidate ties, candidate 0 is the mode
    logits[0, 0, 1] += 40.0                   # a peak at the first candidate
    logits[0, 47, 2] += 40.0                  # ... and at the last
    logits[1, 10, 3] = logits[1, 30, 3] = 60.0  # two equal peaks: the first wins
    logits[1, :, 4] *= 0.01                   # nearly flat
    disp, conf = WindowedRegression(4)(logits)
    ref_disp, ref_conf = (t[:, 0].numpy() for t in windowed_regression(torch.from_numpy(logits), 4))
    np.testing.assert_allclose(disp, ref_disp, atol=2e-5)
    np.testing.assert_allclose(conf, ref_conf, atol=2e-6)
    assert disp[1, 3].max() < 12  # the first of the two peaks
    with pytest.raises(ValueError):
        WindowedRegression(0)


def test_the_service_says_where_the_stage_runs(client):
    models = {m["name"]: m for m in client.get("/v1/models").json()["models"]}
    assert models["dbstereo-tiny"]["stage"] == "native"
    assert models["dbstereo-tiny"]["implementations"] == {"network": "native", "stage": "native", "half_stage": "native",
                                                          "deep_stage": "native"}
    # ... and how the views the network sees are smoothed: what its card says, as the runtime reads it.
    # ... and at how many phases of its grid the network runs (runtime/grid_phases.py).
    for name, m in models.items():
        card = Manifest.read(ROOT / "model_store" / name / "model.json")
        assert (m["network_view_sigma"], m["network_phases"]) == (card.network_view_sigma, card.network_phases)
        assert m["profiles"]["fast"]["network_phases"] == 1
    assert models["dbstereo-tiny"]["network_view_sigma"] > 0


@pytest.mark.slow
def test_kernel_cache_goes_to_the_writable_directory_even_if_numba_was_imported_first(tmp_path):
    """In the read-only container only $TMPDIR is writable: numba's default cache places (next to
    the source, $HOME) fail there with "no locator available". numba reads NUMBA_CACHE_DIR once, at
    its first import, so the stage must point it at the cache itself, whoever imported numba first."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"} | {"TMPDIR": str(tmp_path)}
    code = ("import numba\n"
            "from dbstereo.manifest import Manifest\n"
            "from dbstereo.runtime.executor import StereoRuntime\n"
            f"assert StereoRuntime({str(SHIPPED[0])!r}).implementation == 'native'\n"
            "print(numba.config.CACHE_DIR)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(tmp_path / "dbstereo-numba")


@pytest.mark.slow
def test_a_second_process_loads_the_compiled_kernels_from_the_cache():
    """numba caches a kernel under its module and name; the kernels used to be closures, which
    it looked up by per-process objects, so every process (each replica, each test server)
    compiled them all again, about 45 s on 2 cores. Here this process has run the stage, the
    context upsampler and the cost volume (so the cache holds them), and a fresh interpreter on
    the same cache must compile nothing."""
    import os
    import subprocess
    import sys

    from dbstereo.runtime.guided_settings import StageSettings
    from dbstereo.runtime.guided_stage import GuidedStage

    man = Manifest.read(SHIPPED[0] / "model.json")
    left, right = (v.transpose(2, 0, 1).astype(np.float32) / 255 for v in stereo_pair(32, 48, shift=4))
    GuidedStage(StageSettings.from_config(man.config))(np.full((32, 48), 4.0, np.float32), left, right)
    from dbstereo.runtime.context_upsampler import ContextUpsampler

    ContextUpsampler()(np.full((1, 8, 12), 1.0, np.float32), np.full((1, 8, 12), 0.5, np.float32),
                       np.zeros((1, 144, 8, 12), np.float32), np.zeros((1, 9, 32, 48), np.float32))
    from dbstereo.runtime.cost_volume import CostVolume

    CostVolume(2, 4)(np.ones((1, 4, 3, 6), np.float32), np.ones((1, 4, 3, 6), np.float32))
    upsample = ("ContextUpsampler()(np.full((1, 8, 12), 1.0, np.float32), np.full((1, 8, 12), 0.5, np.float32), "
                "np.zeros((1, 144, 8, 12), np.float32), np.zeros((1, 9, 32, 48), np.float32))\n"
                "from dbstereo.runtime.cost_volume import CostVolume, kernels as cv_kernels\n"
                "CostVolume(2, 4)(np.ones((1, 4, 3, 6), np.float32), np.ones((1, 4, 3, 6), np.float32))\n")
    code = ("import numpy as np\n"
            "from dbstereo.manifest import Manifest\n"
            "from dbstereo.runtime.guided_settings import StageSettings\n"
            "from dbstereo.runtime.guided_stage import GuidedStage, kernels\n"
            "from dbstereo.runtime.context_upsampler import ContextUpsampler, kernels as up_kernels\n"
            f"man = Manifest.read({str(SHIPPED[0] / 'model.json')!r})\n"
            "v = np.random.default_rng(0).random((3, 32, 48), dtype=np.float32)\n"
            "GuidedStage(StageSettings.from_config(man.config))(np.full((32, 48), 4.0, np.float32), v, v)\n"
            + upsample +
            "k = kernels()\n"
            "fs = [k.prepare, k.propagate, k.search, up_kernels().convex_upsample,\n"
            "      cv_kernels().groupwise_correlation, k.box_mean]\n"
            "print(sum(len(f.stats.cache_misses) for f in fs), sum(sum(f.stats.cache_hits.values()) for f in fs[:5]))\n")
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ), capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    misses, hits = (int(x) for x in out.stdout.split())
    assert misses == 0 and hits >= 5, out.stdout


@pytest.mark.slow
def test_the_stage_threads_wait_passively():
    """numba's OpenMP layer (libgomp) spins idle threads after each parallel kernel by default,
    taking the cores the next network run needs; the runtime asks it to wait passively before
    libgomp starts. In a fresh interpreter, after a stage call, libgomp was started with
    OMP_WAIT_POLICY=PASSIVE (and a user's own value wins). What that saves in CPU time is
    measured by bench.idle_cpu, not here."""
    import os
    import subprocess
    import sys

    code = ("import os, numpy as np, numba\n"
            "from dbstereo.manifest import Manifest\n"
            "from dbstereo.runtime.guided_settings import StageSettings\n"
            "from dbstereo.runtime.guided_stage import GuidedStage\n"
            f"man = Manifest.read({str(SHIPPED[0] / 'model.json')!r})\n"
            "v = np.random.default_rng(0).random((3, 64, 96), dtype=np.float32)\n"
            "GuidedStage(StageSettings.from_config(man.config))(np.full((64, 96), 4.0, np.float32), v, v)\n"
            "print(numba.threading_layer(), os.environ['OMP_WAIT_POLICY'])\n")
    for given, expected in ((None, "PASSIVE"), ("ACTIVE", "ACTIVE")):
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if given:
            env["OMP_WAIT_POLICY"] = given
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                             cwd=ROOT)
        assert out.returncode == 0, out.stderr[-2000:]
        layer, policy = out.stdout.split()
        assert policy == expected, (given, policy)


def _stage_both_ways(overrides: dict, seed: int, spread: float, flat_band: tuple[int, int] | None = None,
                     guess: float = 8.0):
    """The torch stage and the native one on the same noisy pair and noisy prior, for the
    shipped stage settings with ``overrides``: the torch answer, the native answer, the native
    settings, a function giving the native answer with other config keys changed, the left view
    as the stages took it and the prior (``guess`` px plus noise of ``spread``; the surface
    lies at 9 px). ``flat_band`` (x0, x1): those columns of the left view,
    and the columns they match in the right one, one flat grey before the noise (a wall)."""
    import torch

    from dbstereo.config import GUIDED_MATCHING, get_variant
    from dbstereo.net.model import DBStereo
    from dbstereo.runtime.guided_settings import StageSettings
    from dbstereo.runtime.guided_stage import GuidedStage

    cfg = get_variant("tiny", **{**GUIDED_MATCHING, **overrides})
    matching = DBStereo(cfg).matching.eval()
    rng = np.random.default_rng(seed)
    shift = 9
    left, right = stereo_pair(96, 160, shift=shift, seed=3)
    if flat_band is not None:
        (x0, x1), left, right = flat_band, left.copy(), right.copy()
        left[:, x0:x1], right[:, x0 - shift:x1 - shift] = 128, 128
    noisy = [np.clip(v + rng.normal(0, 2, v.shape), 0, 255).astype(np.uint8) for v in (left, right)]
    lt, rt = (v.transpose(2, 0, 1).astype(np.float32) / 255 for v in noisy)
    prior = np.full((96, 160), guess, np.float32) + rng.normal(0, spread, (96, 160)).astype(np.float32)
    with torch.no_grad():
        want = matching(torch.from_numpy(prior)[None, None], torch.from_numpy(lt)[None],
                        torch.from_numpy(rt)[None])[0, 0].numpy()
    settings = StageSettings.from_config(cfg.to_dict())

    def native(**other):
        return GuidedStage(StageSettings.from_config({**cfg.to_dict(), **other}))(prior, lt, rt)

    return want, GuidedStage(settings)(prior, lt, rt), settings, native, lt, prior


def test_the_smoothed_stage_is_the_same_function_in_torch_and_natively():
    """``guided_view_sigma``: the native stage smooths its views with the kernel the torch stage
    convolves with (runtime/view_smoothing.py), and the two agree but for near-tie flips; the
    smoothing changes the answer, and a constant image stays constant."""
    from dbstereo.config import GUIDED_MATCHING
    from dbstereo.runtime.view_smoothing import gaussian_kernel, smooth_views

    k = gaussian_kernel(0.7)
    assert k.size == 7 and abs(float(k.sum()) - 1.0) < 1e-6 and k[3] == k.max()
    flat = np.full((3, 20, 30), 0.25, np.float32)
    np.testing.assert_allclose(smooth_views(flat, 0.7), flat, atol=1e-6)

    assert GUIDED_MATCHING["guided_view_sigma"] == 0.7, "what the shipped folders run"
    want, got, settings, native, _, _ = _stage_both_ways({}, seed=2, spread=0.7)
    assert settings.view_sigma == 0.7
    diff = np.abs(got - want)
    # One near-tie flip moves every pixel the medians then spread it to (about 80 here, by at
    # most a tenth of a pixel with the shipped settings): the share is a count of flips.
    assert np.median(diff) < 1e-4 and (diff > 0.01).mean() <= 0.01 and diff.max() < 0.5
    plain = native(guided_view_sigma=0.0)
    assert (np.abs(plain - got) > 0.01).mean() > 0.05, "the smoothing is what the stage scores on"


def test_the_median_ends_the_stage_the_same_way_in_torch_and_natively():
    """``guided_median_passes``: the stage's answer ends with 5x5 medians (runtime/median_filter.py,
    net/median_filter.py). Both implementations select the same value at every pixel, borders
    included; a pass removes isolated speckle and keeps a step edge where it is; inputs that
    differ by at most e give answers that differ by at most e (near-tie flips are not amplified)."""
    import torch

    from dbstereo.net.median_filter import MedianFilter
    from dbstereo.runtime.median_filter import median_passes

    rng = np.random.default_rng(5)
    disp = np.round(rng.normal(30, 4, (2, 37, 53)), 1).astype(np.float32)  # rounded: many ties
    for passes in (1, 3):
        with torch.no_grad():
            want = MedianFilter(passes)(torch.from_numpy(disp)[:, None])[:, 0].numpy()
        got = np.stack([median_passes(d, passes) for d in disp])
        np.testing.assert_array_equal(got, want)
    first = disp[0]
    assert median_passes(first, 0) is first

    step = np.where(np.arange(64)[None, :] < 30, 40.0, 12.0).astype(np.float32).repeat(48, 0)
    speckled = step.copy()
    spots = rng.integers(3, 45, (40, 2))
    speckled[spots[:, 0], spots[:, 1] + rng.integers(0, 16, 40)] += rng.choice([-25.0, 25.0], 40).astype(np.float32)
    assert (speckled != step).sum() >= 35
    np.testing.assert_array_equal(median_passes(speckled, 1), step)

    e = 0.3
    nudged = disp[0] + rng.uniform(-e, e, disp[0].shape).astype(np.float32)
    assert np.abs(median_passes(nudged, 2) - median_passes(disp[0], 2)).max() <= e + 1e-5


def test_the_stage_with_its_median_is_the_same_function_in_torch_and_natively():
    """The native stage applies the median its settings ask for, as the torch stage does: the two
    agree but for near-tie flips, and the median changes the answer."""
    want, got, settings, native, _, _ = _stage_both_ways({"guided_median_passes": 2}, seed=4, spread=1.5)
    assert settings.median_passes == 2
    diff = np.abs(got - want)
    assert np.median(diff) < 1e-4 and (diff > 0.01).mean() <= 0.005
    assert (np.abs(native(guided_median_passes=0) - got) > 0.01).mean() > 0.05


def test_the_flat_median_is_the_same_in_torch_and_natively_and_smooths_only_flat_pixels():
    """``guided_flat_median_passes``: where the stage's texture mask is off, the answer comes
    from 5x5 medians at half resolution (runtime/median_filter.py's flat_median,
    net/median_filter.py's FlatMedian). The two agree to float rounding; textured pixels keep
    their answer exactly; on a flat patch, a blob-shaped wobble around a plane (what the
    network's grid leaves) is pulled to the plane."""
    import torch

    from dbstereo.net.median_filter import FlatMedian
    from dbstereo.runtime.median_filter import flat_median

    rng = np.random.default_rng(8)
    h, w = 48, 64
    plane = (20.0 + 0.05 * np.arange(w)[None, :] + 0.02 * np.arange(h)[:, None]).astype(np.float32)
    blobs = rng.uniform(-1.5, 1.5, (h // 4, w // 4)).astype(np.float32).repeat(4, 0).repeat(4, 1)
    disp = plane + blobs
    textured = np.zeros((h, w), bool)
    textured[:, : w // 4] = True
    textured[rng.random((h, w)) < 0.1] = True
    for passes in (1, 3):
        with torch.no_grad():
            want = FlatMedian(passes)(torch.from_numpy(disp)[None, None], torch.from_numpy(textured)[None, None])[0, 0]
        got = flat_median(disp, textured, passes)
        np.testing.assert_allclose(got, want.numpy(), atol=1e-4)
        np.testing.assert_array_equal(got[textured], disp[textured])
    assert flat_median(disp, textured, 0) is disp
    inner = ~textured
    inner[:4], inner[-4:], inner[:, -4:] = False, False, False  # away from the borders
    before = np.abs(disp - plane)[inner].mean()
    after = np.abs(flat_median(disp, textured, 3) - plane)[inner].mean()
    assert before > 0.6 and after < 0.5 * before, (before, after)


def test_the_stage_with_its_flat_median_is_the_same_function_in_torch_and_natively():
    """The native stage applies the flat median its settings ask for where its own texture mask
    is off, as the torch stage does: on a noisy pair with a flat band in both views, the two agree
    but for near-tie flips, and the flat median changes the answer in the band only."""
    from dbstereo.runtime.guided_settings import MIN_TEXTURE
    from dbstereo.runtime.view_smoothing import smooth_views

    want, got, settings, native, lt, _ = _stage_both_ways({"guided_flat_median_passes": 3, "guided_weighted_median_passes": 0},
                                                       seed=6, spread=1.5, flat_band=(60, 100))
    assert settings.flat_median_passes == 3
    grey = smooth_views(lt, settings.view_sigma).mean(axis=0)  # what the stage's texture mask reads
    textured = (np.sqrt(np.maximum(cv2.boxFilter(grey * grey, -1, (7, 7)) - cv2.boxFilter(grey, -1, (7, 7)) ** 2, 0))
                > MIN_TEXTURE)
    diff = np.abs(got - want)
    # In the flat band every hypothesis costs nearly the same, so near-tie flips are many there,
    # and the half-resolution medians spread each over their window by a tenth of a pixel or so;
    # leaving the medians out moves a third of the band by more than 0.25 px.
    assert np.median(diff) < 1e-4 and (diff > 0.25).mean() <= 0.005 and (diff[textured] > 0.01).mean() <= 0.005
    changed = np.abs(got - native(guided_flat_median_passes=0)) > 1e-6
    assert changed[:, 66:94].mean() > 0.5 and not changed[textured].any()


def test_the_stage_with_a_flat_prior_weight_is_the_same_function_in_torch_and_natively():
    """``guided_flat_prior_weight``: where the stage's texture mask is off, its propagation rounds
    weigh the distance from the network's answer by their own weight. The torch and native stages
    agree but for near-tie flips, and a heavier weight on a flat band keeps the band on the
    network's answer, where the shared weight lets the stage move it."""
    overrides = {"guided_flat_prior_weight": 0.05, "guided_median_passes": 0, "guided_flat_median_passes": 0,
                 "guided_weighted_median_passes": 0}
    want, got, settings, native, _, prior = _stage_both_ways(overrides, seed=6, spread=1.5, flat_band=(60, 100))
    assert settings.flat_prior_weight == 0.05 and settings.prior_weight == 0.0007
    diff = np.abs(got - want)
    assert np.median(diff) < 1e-4 and (diff > 0.01).mean() <= 0.005
    plain = native(guided_flat_prior_weight=None)
    band = (slice(None), slice(66, 94))
    held, free = np.abs(got - prior)[band].mean(), np.abs(plain - prior)[band].mean()
    assert free > 0.5 and held < 0.2 * free, (held, free)


def test_refining_the_centre_is_the_same_function_in_torch_and_natively_and_places_the_fraction():
    """``guided_centre_refine``: where the search's best hypothesis is the pixel's own disparity,
    the parabola refines it too. The torch and native stages agree but for near-tie flips. From
    a noisy guess around the surface's 9 px, most pixels' own hypothesis wins: off, they keep
    the fraction the guess (or a neighbour's, through the propagation) had; on, the images place
    it, and the answer lies closer to the surface."""
    overrides = {"guided_centre_refine": True, "guided_median_passes": 0, "guided_flat_median_passes": 0,
                 "guided_weighted_median_passes": 0}
    want, got, settings, native, _, _ = _stage_both_ways(overrides, seed=5, spread=0.3, guess=9.0)
    assert settings.centre_refine is True
    diff = np.abs(got - want)
    assert np.median(diff) < 1e-4 and (diff > 0.01).mean() <= 0.005
    kept = native(guided_centre_refine=False)
    inner = (slice(8, -8), slice(24, -8))  # away from the borders and the columns without a match
    on, off = np.abs(got - 9.0)[inner], np.abs(kept - 9.0)[inner]
    assert (np.abs(got - kept)[inner] > 1e-6).mean() > 0.5
    assert on.mean() < off.mean() and np.median(on) < 0.8 * np.median(off), (on.mean(), off.mean())


def test_the_weighted_median_is_the_same_in_torch_and_natively_and_puts_the_edge_on_the_images():
    """``guided_weighted_median_passes`` (runtime/weighted_median.py, net/weighted_median.py):
    both implementations select the same sample at every pixel, borders and ties included. A
    depth edge the answer has ragged, row by row up to 2 px off the grey view's edge, comes
    back onto the view's edge, where plain medians leave some of it off; pixels whose samples
    span less than the minimum range keep their value; a constant guide makes it a plain
    (unweighted) median of the 13 samples."""
    import torch

    from dbstereo.net.weighted_median import WeightedMedian
    from dbstereo.runtime.guided_settings import WEIGHTED_MEDIAN_MIN_RANGE, WEIGHTED_MEDIAN_OFFSETS
    from dbstereo.runtime.median_filter import median_passes
    from dbstereo.runtime.native import numba_module

    numba_module()
    from dbstereo.runtime.weighted_median import weighted_medians

    rng = np.random.default_rng(8)
    h, w = 40, 64
    guide = np.where(np.arange(w)[None, :] < 30, 0.7, 0.3).astype(np.float32).repeat(h, 0)
    guide += rng.normal(0, 0.01, guide.shape).astype(np.float32)
    truth = np.where(np.arange(w)[None, :] < 30, 20.0, 8.0).astype(np.float32).repeat(h, 0)
    edge = 30 + rng.integers(-2, 3, h)  # the answer's edge, row by row up to 2 px off the view's
    disp = np.where(np.arange(w)[None, :] < edge[:, None], 20.0, 8.0).astype(np.float32)
    disp += np.round(rng.normal(0, 0.2, disp.shape), 1).astype(np.float32)  # rounded: ties
    for passes in (1, 2):
        with torch.no_grad():
            want = WeightedMedian(passes, 0.063)(torch.from_numpy(disp)[None, None],
                                                 torch.from_numpy(guide)[None, None])[0, 0].numpy()
        got = weighted_medians(disp, guide, passes, 0.063)
        np.testing.assert_array_equal(got, want)
    got = weighted_medians(disp, guide, 1, 0.063)
    off = lambda d: (np.abs(d - truth) > 2).mean()  # noqa: E731
    assert off(disp) > 0.015 and off(got) == 0.0, (off(disp), off(got))
    assert off(median_passes(disp, 3)) > 0.005, "plain medians leave some of it off"
    smooth = np.full((h, w), 5.0, np.float32) + rng.uniform(0, WEIGHTED_MEDIAN_MIN_RANGE * 0.9, (h, w)).astype(np.float32)
    np.testing.assert_array_equal(weighted_medians(smooth, guide, 2, 0.063), smooth)
    assert weighted_medians(disp, guide, 0, 0.063) is disp
    with pytest.raises(ValueError):
        weighted_medians(disp, guide, 1, 0.0)
    flat = np.full((h, w), 0.5, np.float32)
    plain = weighted_medians(disp, flat, 1, 0.063)
    y, x = 20, 31
    samples = sorted(disp[y + dy, x + dx] for dy, dx in WEIGHTED_MEDIAN_OFFSETS)
    assert len(samples) == 13 and plain[y, x] == samples[6]


def test_the_stage_with_its_weighted_median_is_the_same_function_in_torch_and_natively():
    """The native stage ends with the weighted medians its settings ask for, as the torch stage
    does: the two agree but for near-tie flips, and the passes change the answer."""
    want, got, settings, native, _, _ = _stage_both_ways({"guided_weighted_median_passes": 2}, seed=6, spread=1.5)
    assert settings.weighted_median_passes == 2
    diff = np.abs(got - want)
    assert np.median(diff) < 1e-4 and (diff > 0.01).mean() <= 0.005
    assert (np.abs(native(guided_weighted_median_passes=0) - got) > 0.01).mean() > 0.01


def test_the_census_codes_are_the_same_in_torch_and_natively_and_blind_to_gain_and_offset():
    """The soft census (net/census.py; guided_kernels.census_codes): one code per neighbour in
    [-1, 1], the same values in both implementations (borders included, the native right view's
    padding columns 0), and, on contrast-normalised views, the same codes for a view seen with
    another gain and offset (as the other camera of a pair sees it)."""
    import torch

    from dbstereo.net.census import census_codes
    from dbstereo.net.guided_matching import contrast_normalize
    from dbstereo.runtime.guided_settings import CENSUS_OFFSETS, GRADIENT_WEIGHT, NORMALIZE_EPS, NORMALIZE_WINDOW
    from dbstereo.runtime.guided_stage import kernels

    left, _ = stereo_pair(48, 80, seed=4)
    grey = torch.from_numpy(left.mean(axis=2, dtype=np.float32) / 255)[None, None]
    unit = 1.0 - GRADIENT_WEIGHT

    def codes_of(g):
        return census_codes(unit * contrast_normalize(g, NORMALIZE_WINDOW, NORMALIZE_EPS), unit)

    want = codes_of(grey)[0].numpy()  # (K, H, W)
    assert want.shape[0] == len(CENSUS_OFFSETS) == 8 and want.min() == -1.0 and want.max() == 1.0
    norm = np.ascontiguousarray((unit * contrast_normalize(grey, NORMALIZE_WINDOW, NORMALIZE_EPS))[0, 0].numpy())
    got = kernels().census_codes(norm, 0)
    np.testing.assert_allclose(got.transpose(2, 0, 1), want, atol=1e-5)
    padded = kernels().census_codes(norm, 2)
    assert padded.shape == (48, 84, 8) and not padded[:, :2].any() and not padded[:, -2:].any()
    np.testing.assert_array_equal(padded[:, 2:-2], got)
    other = codes_of(grey * 0.6 + 0.15)[0].numpy()
    assert (np.abs(other - want) > 0.1).mean() < 0.02 and np.median(np.abs(other - want)) < 0.01


def test_the_stage_with_a_census_is_the_same_function_in_torch_and_natively_and_noise_moves_it_less():
    """``guided_census_weight``: half of the stage's per-pixel cost is the soft census. The torch
    and native stages agree but for near-tie flips, the census changes the answer, and two draws
    of the sensor noise move its answer less than the plain cost's where two surfaces meet (the
    sides of a rectangle before a background: share of pixels moved by more than 1 px)."""
    overrides = {"guided_census_weight": 0.5, "guided_median_passes": 0, "guided_flat_median_passes": 0,
                 "guided_weighted_median_passes": 0}
    want, got, settings, native, _, _ = _stage_both_ways(overrides, seed=7, spread=1.5)
    assert settings.census_weight == 0.5
    diff = np.abs(got - want)
    assert np.median(diff) < 1e-4 and (diff > 0.01).mean() <= 0.005
    plain = native(guided_census_weight=0.0)
    assert (np.abs(plain - got) > 0.01).mean() > 0.05
    from dbstereo.runtime.guided_stage import GuidedStage

    full = _shipped_stage_settings()
    moved: dict[float, list[float]] = {0.0: [], 0.5: []}
    for seed in range(6):
        left, right, truth = _depth_edge_pair(seed)
        rng = np.random.default_rng(100 + seed)
        prior = cv2.blur(truth, (9, 9)) + rng.normal(0, 0.3, truth.shape).astype(np.float32)  # a blurry guess
        draws = [[(np.clip(v + rng.normal(0, 2, v.shape), 0, 255) / 255).transpose(2, 0, 1).astype(np.float32)
                  for v in (left, right)] for _ in range(3)]
        for w in moved:
            stage = GuidedStage(replace(full, census_weight=w))
            a, b, c = (stage(prior, *views)[8:-8, 24:-8] for views in draws)
            moved[w].append(((np.abs(a - b) > 1).mean() + (np.abs(b - c) > 1).mean()) / 2)
    assert np.mean(moved[0.5]) < 0.8 * np.mean(moved[0.0]), moved


def _shipped_stage_settings():
    from dbstereo.config import GUIDED_MATCHING, get_variant
    from dbstereo.runtime.guided_settings import StageSettings

    return StageSettings.from_config(get_variant("tiny", **GUIDED_MATCHING).to_dict())


def _depth_edge_pair(seed: int, h: int = 96, w: int = 160, back: int = 6, front: int = 14):
    """A textured rectangle at ``front`` px before a textured background at ``back`` px (uint8
    RGB views), and its true disparity: the two hypotheses every pixel along the rectangle's
    sides has to choose between."""
    rng = np.random.default_rng(seed)

    def texture():
        small = rng.integers(0, 255, (h // 3 + 2, (w + 40) // 3 + 2, 3)).astype(np.uint8)
        return cv2.resize(small, ((w + 40) // 3 * 3 + 6, h + 6), interpolation=cv2.INTER_CUBIC)[:h, : w + 40]

    tb, tf = texture(), texture()
    ys, xs = np.mgrid[0:h, 0:w]

    def inside(x):
        return (x >= 60) & (x < 110) & (ys >= 24) & (ys < 72)

    left = np.where(inside(xs)[..., None], tf[:, :w], tb[:, :w])
    right = np.where(inside(xs + front)[..., None], tf[ys, xs + front], tb[ys, xs + back])
    return left, right, np.where(inside(xs), front, back).astype(np.float32)
