import math

import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.nn import init
from cmfiou_ref.nn.params import Params, StateDictError


def _model(dtype=np.float64):
    rng = np.random.default_rng(0)
    p = Params()
    head = p.scope("roi_head").scope("cls_layers.0")
    head.add("0.weight", init.kaiming_normal(rng, (4, 3), dtype=dtype))
    head.batchnorm("1", 4, dtype=dtype)
    att = p.scope("roi_head.cross_attention_layer_og")
    att.add("pos_en.inv_freq", np.arange(4, dtype=dtype), trainable=False)
    att.add("att.in_proj_weight", init.xavier_normal(rng, (12, 4), dtype=dtype))
    att.add("att.in_proj_bias", init.zeros((12,), dtype=dtype))
    return p


def test_worked_example_names_order_and_flags():
    p = _model()
    assert p.names() == [
        "roi_head.cls_layers.0.0.weight",
        "roi_head.cls_layers.0.1.weight", "roi_head.cls_layers.0.1.bias",
        "roi_head.cls_layers.0.1.running_mean", "roi_head.cls_layers.0.1.running_var",
        "roi_head.cls_layers.0.1.num_batches_tracked",
        "roi_head.cross_attention_layer_og.pos_en.inv_freq",
        "roi_head.cross_attention_layer_og.att.in_proj_weight",
        "roi_head.cross_attention_layer_og.att.in_proj_bias",
    ]
    assert p.buffer_names() == ["roi_head.cls_layers.0.1.running_mean", "roi_head.cls_layers.0.1.running_var",
                                "roi_head.cls_layers.0.1.num_batches_tracked",
                                "roi_head.cross_attention_layer_og.pos_en.inv_freq"]
    assert set(p.grads) == set(p.trainable_names())
    bn = "roi_head.cls_layers.0.1."
    assert p.info(bn + "weight").is_bn and p.info(bn + "running_var").is_bn
    assert not p.info("roi_head.cls_layers.0.0.weight").is_bn
    assert p.info("roi_head.cross_attention_layer_og.att.in_proj_bias").is_bias
    assert not p.info("roi_head.cross_attention_layer_og.att.in_proj_weight").is_bias
    np.testing.assert_array_equal(p[bn + "weight"], np.ones(4))
    np.testing.assert_array_equal(p[bn + "bias"], np.zeros(4))
    np.testing.assert_array_equal(p[bn + "running_mean"], np.zeros(4))
    np.testing.assert_array_equal(p[bn + "running_var"], np.ones(4))
    nbt = p[bn + "num_batches_tracked"]
    assert nbt.shape == () and nbt.dtype == np.int64 and nbt == 0
    assert p.numel() == 12 + 4 + 4 + 48 + 12
    assert p.scope("roi_head")["cls_layers.0.0.weight"] is p["roi_head.cls_layers.0.0.weight"]


def test_add_refuses_bad_entries():
    p = _model()
    with pytest.raises(InputError, match="already registered"):
        p.add("roi_head.cls_layers.0.0.weight", np.zeros(2))
    for bad in ["", "a..b", ".a", "a."]:
        with pytest.raises(InputError, match="name"):
            p.add(bad, np.zeros(2))
    with pytest.raises(InputError, match="x.w: a trainable parameter must be float32 or float64"):
        p.add("x.w", np.zeros(2, np.int64))
    with pytest.raises(InputError, match="x.w: expected finite"):
        p.add("x.w", np.array([1.0, np.nan]))
    with pytest.raises(InputError, match="x.w: expected a numpy array"):
        p.add("x.w", [1.0])
    with pytest.raises(KeyError, match="nope"):
        p["nope"]


def test_state_dict_is_a_copy_and_load_is_in_place():
    p = _model()
    sd = p.state_dict()
    assert list(sd) == p.names()
    w = p["roi_head.cls_layers.0.0.weight"]
    sd["roi_head.cls_layers.0.0.weight"][...] = 7.0
    assert not np.any(w == 7.0)  # the state_dict is a copy
    p.load_state_dict(sd)
    assert p["roi_head.cls_layers.0.0.weight"] is w  # same array object, new values
    np.testing.assert_array_equal(w, 7.0)
    sd["roi_head.cls_layers.0.1.num_batches_tracked"] = np.array(5, np.int64)
    p.load_state_dict(sd)
    assert p["roi_head.cls_layers.0.1.num_batches_tracked"] == 5


def test_load_state_dict_names_every_offending_key_and_changes_nothing():
    p = _model()
    before = p.state_dict()
    sd = p.state_dict()
    del sd["roi_head.cls_layers.0.1.running_var"]
    sd["roi_head.unknown.weight"] = np.zeros(3)
    sd["roi_head.cls_layers.0.0.weight"] = np.zeros((3, 4))
    sd["roi_head.cross_attention_layer_og.att.in_proj_bias"] = np.zeros(12, np.float32)
    sd["roi_head.cls_layers.0.1.weight"] = sd["roi_head.cls_layers.0.1.weight"] * 0  # a valid change
    with pytest.raises(StateDictError) as e:
        p.load_state_dict(sd)
    msg = str(e.value)
    assert "missing key 'roi_head.cls_layers.0.1.running_var'" in msg
    assert "unexpected key 'roi_head.unknown.weight'" in msg
    assert "shape mismatch for 'roi_head.cls_layers.0.0.weight': checkpoint (3, 4), model (4, 3)" in msg
    assert "dtype mismatch for 'roi_head.cross_attention_layer_og.att.in_proj_bias'" in msg
    for k, v in before.items():
        np.testing.assert_array_equal(p[k], v)  # nothing was loaded
    # strict=False ignores missing / unexpected keys but not shapes
    with pytest.raises(StateDictError, match="shape mismatch"):
        p.load_state_dict(sd, strict=False)


def test_load_state_dict_cast_and_non_finite():
    p = _model()
    sd = {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in p.state_dict().items()}
    sd["roi_head.cls_layers.0.0.weight"][...] = 0.25
    with pytest.raises(StateDictError, match="dtype mismatch"):
        p.load_state_dict(sd)
    p.load_state_dict(sd, cast=True)
    assert p["roi_head.cls_layers.0.0.weight"].dtype == np.float64
    np.testing.assert_array_equal(p["roi_head.cls_layers.0.0.weight"], 0.25)
    sd["roi_head.cls_layers.0.0.weight"][0, 0] = np.inf
    with pytest.raises(StateDictError, match="roi_head.cls_layers.0.0.weight.*non-finite"):
        p.load_state_dict(sd, cast=True)


def test_grads_zero_and_accumulate():
    p = _model(np.float32)
    name = "roi_head.cls_layers.0.0.weight"
    assert p.grads[name].dtype == np.float32 and p.grads[name].shape == (4, 3)
    p.accumulate_grad(name, np.ones((4, 3), np.float32))
    p.accumulate_grad(name, np.ones((4, 3), np.float32))
    np.testing.assert_array_equal(p.grads[name], 2.0)
    with pytest.raises(InputError, match=f"grad of {name}"):
        p.accumulate_grad(name, np.ones((3, 4), np.float32))
    with pytest.raises(InputError, match=f"grad of {name}"):
        p.accumulate_grad(name, np.ones((4, 3), np.float64))
    with pytest.raises(KeyError, match="not a trainable"):
        p.accumulate_grad("roi_head.cls_layers.0.1.running_mean", np.ones(4, np.float32))
    p.grads[name] = None
    p.zero_grad()
    np.testing.assert_array_equal(p.grads[name], 0.0)


def test_fans_by_layout():
    assert init.fans((64, 32)) == (32, 64)  # Linear (Co, Ci)
    assert init.fans((64, 32, 3, 3)) == (288, 576)  # Conv2d (Co, Ci, k, k)
    assert init.fans((256, 1)) == (1, 256)  # Conv1d kernel 1 as (Co, Ci)
    assert init.fans((128, 64, 2, 2)) == (256, 512)  # ConvTranspose2d (Ci, Co, k, k): torch's quirk
    assert init.fans((16, 3, 3, 3, 4), "spconv") == (4 * 27, 16 * 27)  # spconv 2.x (Co, kz, ky, kx, Ci)
    assert init.fans((32, 3, 1, 1, 64), "spconv") == (64 * 3, 32 * 3)
    assert init.fans((8, 3, 3, 5), "spconv") == (45, 72)  # 2-D sparse (Co, ku, kv, Ci)
    with pytest.raises(InputError, match="layout"):
        init.fans((2, 2), "hwio")
    with pytest.raises(InputError, match="shape"):
        init.fans((5,))


def test_initialiser_statistics_and_determinism():
    rng = np.random.default_rng(1)
    n = 200_000
    w = init.kaiming_normal(rng, (n // 50, 50))
    assert abs(w.std() / math.sqrt(2 / 50) - 1) < 0.01 and abs(w.mean()) < 1e-3
    w = init.kaiming_normal(rng, (n // 108, 3, 3, 3, 4), "spconv")
    assert abs(w.std() / math.sqrt(2 / 108) - 1) < 0.01
    w = init.xavier_normal(rng, (400, 500))
    assert abs(w.std() / math.sqrt(2 / 900) - 1) < 0.01
    w = init.kaiming_uniform(rng, (n // 30, 30))
    bound = math.sqrt(2 / 6) * math.sqrt(3 / 30)  # a = sqrt(5): torch's default init
    assert w.max() <= bound and w.min() >= -bound and w.max() > 0.99 * bound
    w = init.xavier_uniform(rng, (300, 100))
    assert abs(w).max() <= math.sqrt(6 / 400)
    w = init.normal(rng, (n,), 0.001)
    assert abs(w.std() / 0.001 - 1) < 0.01
    b = init.default_bias_uniform(rng, 1000, 16)
    assert abs(b).max() <= 0.25
    np.testing.assert_array_equal(init.kaiming_normal(np.random.default_rng(3), (4, 5)),
                                  init.kaiming_normal(np.random.default_rng(3), (4, 5)))
    w32 = init.kaiming_normal(np.random.default_rng(3), (4, 5), dtype=np.float32)
    assert w32.dtype == np.float32
    np.testing.assert_array_equal(w32, init.kaiming_normal(np.random.default_rng(3), (4, 5)).astype(np.float32))
    assert init.kaiming_normal(rng, (0, 5)).shape == (0, 5)
    with pytest.raises(InputError, match="rng"):
        init.kaiming_normal(np.random.RandomState(0), (2, 2))
    with pytest.raises(InputError, match="dtype"):
        init.zeros((2,), dtype=np.int32)


def test_prior_bias_and_constants():
    b = init.prior_bias(3)
    np.testing.assert_allclose(b, -math.log(99.0), rtol=1e-15)
    assert b[0] == pytest.approx(-4.59511985013459, abs=1e-13)
    # sigmoid(prior) == pi
    np.testing.assert_allclose(1 / (1 + np.exp(-b)), 0.01, rtol=1e-13)
    with pytest.raises(InputError, match="pi"):
        init.prior_bias(3, pi=1.0)
    np.testing.assert_array_equal(init.ones((2, 2), np.float32), np.ones((2, 2), np.float32))
