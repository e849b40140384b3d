"""train.precise_bn / ops.batchnorm.cumulative_statistics: the running statistics become the plain mean of
the batch statistics seen inside the block; outside it the momentum update is unchanged."""

import numpy as np
import pytest

from cmfiou_ref.models import build_detector, load_config, synthetic_batch
from cmfiou_ref.models.config import validate_config
from cmfiou_ref.ops.batchnorm import batch_norm, cumulative_statistics
from cmfiou_ref.train.precise_bn import recalibrate


def _bn(x, rm, rv, momentum=0.1):
    C = x.shape[1]
    return batch_norm(x, np.ones(C), np.zeros(C), rm, rv, training=True, momentum=momentum, eps=1e-5)


def test_cumulative_statistics_are_the_mean_of_the_batches():
    rng = np.random.default_rng(0)
    xs = [rng.normal(k, 1.0 + k, (5 + k, 3)) for k in range(3)]
    rm, rv = np.full(3, 7.0), np.full(3, 9.0)
    with cumulative_statistics() as cs:
        for x in xs:
            _bn(x, rm, rv)
    np.testing.assert_allclose(rm, np.mean([x.mean(0) for x in xs], axis=0), rtol=1e-14)
    np.testing.assert_allclose(rv, np.mean([x.var(0, ddof=1) for x in xs], axis=0), rtol=1e-14)
    assert list(cs.counts.values()) == [3]
    # outside the block: torch's momentum update again
    before_m, before_v = rm.copy(), rv.copy()
    _bn(xs[0], rm, rv, momentum=0.1)
    np.testing.assert_array_equal(rm, 0.1 * xs[0].mean(0) + 0.9 * before_m)
    np.testing.assert_array_equal(rv, 0.1 * xs[0].var(0, ddof=1) + 0.9 * before_v)
    with pytest.raises(ValueError, match="re-entrant"):
        with cumulative_statistics():
            with cumulative_statistics():
                pass


def test_recalibrate_averages_each_bn_over_the_batches(monkeypatch):
    """Every BN the first stage runs (sparse, BEV, dense) ends with the mean of the statistics its two
    training forwards computed (recorded through ops.batchnorm.update_running); weights and
    num_batches_tracked do not change."""
    import cmfiou_ref.ops.batchnorm as bn_ops
    import cmfiou_ref.ops.dense as dense_ops

    cfg = dict(load_config("tiny"))
    cfg["MODEL"] = dict(cfg["MODEL"], BACKBONE_3D=dict(cfg["MODEL"]["BACKBONE_3D"], LAYER_DISCARD=False))
    cfg = validate_config(cfg)  # no training-only voxel discard: the same voxels in every forward
    det = build_detector(cfg, seed=0, dtype=np.float64, to_stage="dense_head")
    batches = [synthetic_batch(cfg, seed=s, training=True, rng=np.random.default_rng(s)) for s in (0, 1)]
    before = det.state_dict()
    seen = {}
    real = bn_ops.update_running

    def record(rm, rv, mean, unbiased, momentum):
        seen.setdefault(id(rm), []).append((mean.copy(), unbiased.copy()))
        real(rm, rv, mean, unbiased, momentum)

    monkeypatch.setattr(bn_ops, "update_running", record)
    monkeypatch.setattr(dense_ops, "update_running", record)
    for b in batches:  # plain training forwards from the same weights: each BN's batch statistics
        det.load_state_dict(before)
        det.forward(b, True)
    monkeypatch.setattr(bn_ops, "update_running", real)
    monkeypatch.setattr(dense_ops, "update_running", real)
    det.load_state_dict(before)
    assert recalibrate(det, batches, np.random.default_rng(1)) == 2
    after = det.state_dict()
    by_id = {id(det.params[n]): n for n in det.params.names() if n.endswith("running_mean")}
    assert set(seen) <= set(by_id) and len(seen) > 20
    for i in set(by_id) - set(seen):  # built for upstream's keys but never run (vir_conv1's stride-1 down_layer)
        np.testing.assert_array_equal(after[by_id[i]], before[by_id[i]])
    for i, stats in seen.items():
        name = by_id[i]
        assert len(stats) == 2, name
        np.testing.assert_allclose(after[name], 0.5 * (stats[0][0] + stats[1][0]), rtol=1e-12, atol=1e-300)
        var = name[:-len("running_mean")] + "running_var"
        np.testing.assert_allclose(after[var], 0.5 * (stats[0][1] + stats[1][1]), rtol=1e-12, atol=1e-300)
    for k, v in before.items():
        if "running_" not in k:
            np.testing.assert_array_equal(after[k], v, err_msg=k)  # weights and num_batches_tracked untouched
