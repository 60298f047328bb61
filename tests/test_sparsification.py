"""The sparsification curve: a confidence that ranks errors perfectly matches the oracle, one that
ranks them backwards is worse than keeping everything."""

import numpy as np

from dbstereo.metrics import mean_sparsification, sparsification


def test_curve_against_the_oracle():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 50, (40, 50)).astype(np.float32)
    err = np.where(rng.random(gt.shape) < 0.3, 5.0, 0.5).astype(np.float32)  # 30 % bad pixels
    pred = gt + err
    perfect = sparsification(pred, -err, gt, 192)
    assert perfect["kept_percent"] == [50.0, 70.0, 90.0, 100.0]
    assert perfect["bad"] == perfect["oracle"]
    assert perfect["oracle"][0] == 0.0 and abs(perfect["bad"][-1] - 100 * (err > 2).mean()) < 1e-9
    backwards = sparsification(pred, err, gt, 192)
    assert backwards["bad"][0] > backwards["bad"][-1] > backwards["oracle"][0]
    flat = sparsification(pred, np.ones_like(err), gt, 192)
    assert abs(flat["bad"][-1] - flat["oracle"][-1]) < 1e-9  # keeping all, every ranking agrees
    mean = mean_sparsification([perfect, backwards])
    assert np.allclose(mean["bad"], (np.array(perfect["bad"]) + np.array(backwards["bad"])) / 2)


def test_invalid_ground_truth_is_left_out():
    gt = np.full((10, 10), 10.0, np.float32)
    gt[:5] = np.inf
    pred = gt.copy()
    pred[5:, :5] += 3.0  # half of the valid pixels are bad
    conf = np.where(np.arange(10)[None, :] < 5, 0.1, 0.9) * np.ones((10, 1))
    curve = sparsification(pred, conf, gt, 192)
    assert curve["bad"][0] == 0.0 and curve["bad"][-1] == 50.0
