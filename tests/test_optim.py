import json
import math

import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.cli import main
from cmfiou_ref.nn.params import Params
from cmfiou_ref.train.optim import Adam, AdamOneCycle, OneCycle, annealing_cos, clip_grad_norm, format_schedule

CFG = {"OPTIMIZER": "adam_onecycle", "LR": 0.01, "WEIGHT_DECAY": 0.01, "MOMENTUM": 0.9, "MOMS": [0.95, 0.85],
       "PCT_START": 0.4, "DIV_FACTOR": 10, "DECAY_STEP_LIST": [35, 45], "LR_DECAY": 0.1, "LR_CLIP": 1e-7,
       "LR_WARMUP": False, "WARMUP_EPOCH": 1, "GRAD_NORM_CLIP": 10}


def test_annealing_cos_endpoints_and_middle():
    assert annealing_cos(1.0, 3.0, 0.0) == 1.0
    assert annealing_cos(1.0, 3.0, 1.0) == pytest.approx(3.0, abs=1e-15)
    assert annealing_cos(1.0, 3.0, 0.5) == pytest.approx(2.0, abs=1e-15)


def test_onecycle_worked_example():
    # T = 10, pct_start 0.4: phase 1 is steps 0..3 (a1 = 4), phase 2 steps 4..9 over 6 steps
    s = OneCycle(10, 0.01, (0.95, 0.85), 10.0, 0.4)
    assert s.phase_boundary == 4
    lr0, m0 = s(0)
    assert lr0 == pytest.approx(0.001, rel=1e-14) and m0 == 0.95
    lr2, m2 = s(2)  # pct 0.5 of phase 1: the midpoints
    assert lr2 == pytest.approx(0.0055, rel=1e-14) and m2 == pytest.approx(0.9, rel=1e-14)
    assert s(4) == (0.01, 0.85)  # exactly lr_max at the boundary
    lr7, m7 = s(7)  # pct 0.5 of phase 2
    assert lr7 == pytest.approx((0.01 + 1e-7) / 2, rel=1e-14) and m7 == pytest.approx(0.9, rel=1e-14)
    lr9, m9 = s(9)  # pct 5/6: never quite the final lr
    c = math.cos(math.pi * 5 / 6) + 1
    assert lr9 == pytest.approx(1e-7 + (0.01 - 1e-7) / 2 * c, rel=1e-14)
    assert m9 == pytest.approx(0.95 + (0.85 - 0.95) / 2 * c, rel=1e-14)
    assert lr9 > s.final_lr == pytest.approx(1e-7)
    lrs = [s(i)[0] for i in range(10)]
    assert np.all(np.diff(lrs[:5]) > 0) and np.all(np.diff(lrs[4:]) < 0)


def test_onecycle_refuses_bad_arguments():
    with pytest.raises(InputError, match="total_steps"):
        OneCycle(2, 0.01, pct_start=0.4)  # int(0.8) == 0: upstream divides by zero
    with pytest.raises(InputError, match="pct_start"):
        OneCycle(10, 0.01, pct_start=1.0)
    with pytest.raises(InputError, match="moms"):
        OneCycle(10, 0.01, moms=(0.9,))
    with pytest.raises(InputError, match="lr_max"):
        OneCycle(10, 0.0)
    s = OneCycle(10, 0.01)
    for bad in (-1, 10, 2.5):
        with pytest.raises(InputError, match="step"):
            s(bad)


def test_onecycle_from_openpcdet_config_and_format():
    s = OneCycle.from_config(CFG, 1000)
    assert (s.lr_max, s.moms, s.div_factor, s.pct_start, s.phase_boundary) == (0.01, (0.95, 0.85), 10.0, 0.4, 400)
    with pytest.raises(InputError, match="adam_onecycle"):
        OneCycle.from_config(dict(CFG, OPTIMIZER="sgd"), 1000)
    text = format_schedule(s, every=250)
    lines = text.splitlines()
    steps = [int(line.split()[0]) for line in lines[2:]]
    assert steps == [0, 250, 399, 400, 500, 750, 999]
    assert "1.00000000e-02" in lines[2 + steps.index(400)]
    assert "phase boundary at step 400" in lines[0]


def test_lr_schedule_command(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["lr-schedule", "--total-steps", "50", "--every", "10", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "phase boundary at step 20" in printed
    data = json.loads(out.read_text())
    assert len(data["steps"]) == 50 and data["steps"][20]["lr"] == 0.01
    s = OneCycle(50, 0.01)
    assert [r["lr"] for r in data["steps"]] == [s(i)[0] for i in range(50)]
    assert main(["lr-schedule", "--total-steps", "2"]) == 2


def _params(dtype=np.float64):
    p = Params()
    p.add("conv.0.weight", np.array([[1.0, -2.0], [0.5, 3.0]], dtype))
    p.add("conv.1.weight", np.array([1.0, 1.0], dtype), is_bn=True)
    p.add("conv.1.bias", np.array([0.0, 0.1], dtype), is_bn=True)
    p.add("conv.1.running_mean", np.zeros(2, dtype), trainable=False, is_bn=True)
    return p


def test_adam_first_step_by_hand():
    p = _params()
    opt = Adam(p, weight_decay=0.01, betas=(0.9, 0.99), lr=0.1)
    g = {"conv.0.weight": np.array([[0.5, -1.0], [2.0, 0.0]]), "conv.1.weight": np.array([1.0, -1.0]),
         "conv.1.bias": np.array([0.25, 0.25])}
    before = {k: v.copy() for k, v in p.items()}
    opt.step(g)
    for k, gk in g.items():
        decayed = before[k] * (1 - 0.01 * 0.1)
        m = 0.1 * gk
        v = 0.01 * gk * gk
        want = decayed - (0.1 / 0.1) * m / (np.sqrt(v) / math.sqrt(0.01) + 1e-8)
        np.testing.assert_allclose(p[k], want, rtol=1e-15, atol=1e-16)
    assert opt.steps == {"conv.0.weight": 1, "conv.1.weight": 1, "conv.1.bias": 1}
    np.testing.assert_array_equal(p["conv.1.running_mean"], 0.0)  # buffers are never touched
    # the zero gradient entry moves only by the decay
    assert p["conv.0.weight"][1, 1] == before["conv.0.weight"][1, 1] * (1 - 0.001)


def test_bn_wd_false_exempts_bn_and_none_grads_are_skipped():
    p = _params()
    opt = Adam(p, weight_decay=0.5, bn_wd=False, lr=0.1)
    before = {k: v.copy() for k, v in p.items()}
    opt.step({"conv.0.weight": None, "conv.1.weight": None, "conv.1.bias": None})
    # no gradients: Adam skips all; true_wd still decays the non-BN group; BN exempt
    np.testing.assert_array_equal(p["conv.0.weight"], before["conv.0.weight"] * (1 - 0.05))
    np.testing.assert_array_equal(p["conv.1.weight"], before["conv.1.weight"])
    np.testing.assert_array_equal(p["conv.1.bias"], before["conv.1.bias"])
    assert opt.steps == {}
    opt.bn_wd = True
    opt.step({"conv.0.weight": None, "conv.1.weight": None, "conv.1.bias": None})
    np.testing.assert_array_equal(p["conv.1.weight"], before["conv.1.weight"] * (1 - 0.05))


def test_coupled_weight_decay_when_true_wd_false():
    p = _params()
    q = _params()
    g = {k: np.full_like(p[k], 0.3) for k in p.trainable_names()}
    Adam(p, weight_decay=0.1, true_wd=False, lr=0.01).step(g)
    # torch Adam L2: the same as stepping with g + wd * p and no decay
    g2 = {k: g[k] + 0.1 * q[k] for k in g}
    Adam(q, weight_decay=0.0, lr=0.01).step(g2)
    for k in g:
        np.testing.assert_array_equal(p[k], q[k])


def test_clip_grad_norm_worked_example():
    p = Params()
    p.add("a.weight", np.zeros(2))
    p.add("b.weight", np.zeros((1,)))
    p.grads["a.weight"][...] = [3.0, 0.0]
    p.grads["b.weight"][...] = [4.0]
    assert clip_grad_norm(p, 10.0) == 5.0
    np.testing.assert_array_equal(p.grads["a.weight"], [3.0, 0.0])  # coef clamped to 1: unchanged
    assert clip_grad_norm(p, 1.0) == 5.0
    coef = 1.0 / (5.0 + 1e-6)
    np.testing.assert_array_equal(p.grads["a.weight"], [3.0 * coef, 0.0])
    np.testing.assert_array_equal(p.grads["b.weight"], [4.0 * coef])
    p.grads["b.weight"] = None
    assert clip_grad_norm(p, 1.0) == pytest.approx(3.0 * coef, rel=1e-15)
    p.grads["a.weight"][0] = np.nan
    with pytest.raises(InputError, match="grad of a.weight: expected finite"):
        clip_grad_norm(p, 1.0)
    p.grads["a.weight"] = np.zeros(3)
    with pytest.raises(InputError, match="grad of a.weight: expected shape"):
        clip_grad_norm(p, 1.0)
    with pytest.raises(InputError, match="'nope' is not a trainable"):
        clip_grad_norm(p, 1.0, grads={"nope": np.zeros(1)})


def _train(opt, p, rng, steps):
    out = []
    for _ in range(steps):
        p.zero_grad()
        for k in p.trainable_names():
            p.accumulate_grad(k, (20 * rng.standard_normal(p[k].shape)).astype(p[k].dtype))
        out.append(opt.step())
    return out


def test_adam_onecycle_float32_stays_float32_and_clips():
    p = _params(np.float32)
    opt = AdamOneCycle.from_config(p, CFG, total_steps=10)
    info = _train(opt, p, np.random.default_rng(0), 3)
    assert all(p[k].dtype == np.float32 for k in p)
    assert all(a.dtype == np.float32 for a in opt.state_arrays().values())
    assert info[0]["lr"] == pytest.approx(0.001, rel=1e-14) and info[0]["beta1"] == 0.95
    assert info[0]["grad_norm"] > 10  # clipped
    norm = math.sqrt(sum(float(np.sum(g.astype(np.float64) ** 2)) for g in p.grads.values()))
    assert norm == pytest.approx(10.0, rel=1e-5)
    _train(opt, p, np.random.default_rng(0), 7)
    with pytest.raises(InputError, match="all taken"):
        opt.step()


def test_adam_onecycle_matches_manual_loop():
    """AdamOneCycle == schedule(i) -> Adam.lr, beta1; clip; Adam.step (the upstream loop)."""
    p, q = _params(), _params()
    a = AdamOneCycle(p, 8, lr_max=0.02, weight_decay=0.01)
    sched = OneCycle(8, 0.02)
    b = Adam(q, weight_decay=0.01, betas=(0.95, 0.99))
    r1, r2 = np.random.default_rng(4), np.random.default_rng(4)
    for i in range(8):
        _train(a, p, r1, 1)
        q.zero_grad()
        for k in q.trainable_names():
            q.accumulate_grad(k, 20 * r2.standard_normal(q[k].shape))
        b.lr, b.beta1 = sched(i)
        clip_grad_norm(q, 10.0)
        b.step()
    for k in p:
        np.testing.assert_array_equal(p[k], q[k])


def test_bn_wd_changes_the_trajectory():
    # guards the validation against torch: the flag must matter
    p, q = _params(), _params()
    _train(AdamOneCycle(p, 10, weight_decay=0.5, bn_wd=True), p, np.random.default_rng(2), 10)
    _train(AdamOneCycle(q, 10, weight_decay=0.5, bn_wd=False), q, np.random.default_rng(2), 10)
    assert np.max(np.abs(p["conv.1.weight"] - q["conv.1.weight"])) > 1e-4
    np.testing.assert_array_equal(p["conv.0.weight"], q["conv.0.weight"])  # non-BN group identical


def test_state_round_trip_is_bit_exact():
    p = _params()
    opt = AdamOneCycle(p, 12)
    rng = np.random.default_rng(7)
    _train(opt, p, rng, 5)
    arrays, meta = opt.state_arrays(), json.loads(json.dumps(opt.state_json()))
    q = Params()
    for k, v in p.items():
        q.add(k, v.copy(), trainable=p.info(k).trainable, is_bn=p.info(k).is_bn)
    opt2 = AdamOneCycle(q, 12)
    opt2.load_state(arrays, meta)
    assert opt2.iteration == 5 and opt2.adam.beta1 == opt.adam.beta1
    rng2 = np.random.Generator(np.random.PCG64())
    rng2.bit_generator.state = rng.bit_generator.state
    _train(opt, p, rng, 7)
    _train(opt2, q, rng2, 7)
    for k in p:
        np.testing.assert_array_equal(p[k], q[k])
    with pytest.raises(InputError, match="schedule"):
        AdamOneCycle(q, 13).load_state(arrays, meta)
    bad = dict(arrays)
    bad["exp_avg/conv.0.weight"] = np.zeros((3, 3))
    with pytest.raises(InputError, match="exp_avg/conv.0.weight"):
        AdamOneCycle(q, 12).load_state(bad, meta)


def test_adam_validates_inputs():
    p = _params()
    with pytest.raises(InputError, match="params"):
        Adam({"a": np.zeros(2)})
    with pytest.raises(InputError, match="betas"):
        Adam(p, betas=(1.0, 0.99))
    opt = Adam(p, lr=0.1)
    before = p.state_dict()
    g = {k: np.ones_like(p[k]) for k in p.trainable_names()}
    g["conv.1.bias"] = np.array([np.inf, 0.0])
    with pytest.raises(InputError, match="grad of conv.1.bias"):
        opt.step(g)
    for k, v in before.items():
        np.testing.assert_array_equal(p[k], v)  # refused before any change


def test_zero_size_parameter():
    p = _params()
    p.add("empty.weight", np.zeros((0, 3)))
    opt = AdamOneCycle(p, 5)
    info = _train(opt, p, np.random.default_rng(1), 2)
    assert p["empty.weight"].shape == (0, 3) and opt.adam.steps["empty.weight"] == 2
    assert all(np.isfinite(i["grad_norm"]) for i in info)
    q = Params()
    q.add("empty.weight", np.zeros((0,)))
    assert clip_grad_norm(q, 10.0) == 0.0


def test_skip_reproduces_upstreams_unoptimised_in_proj():
    from cmfiou_ref.train.optim import upstream_unoptimised

    def model():
        p = _params()
        att = p.scope("roi_head.cross_attention_layer_og.att")
        att.add("in_proj_weight", np.full((6, 2), 0.5))
        att.add("in_proj_bias", np.zeros(6))
        att.add("out_proj.weight", np.full((2, 2), 0.5))
        return p

    p, q = model(), model()
    skip = upstream_unoptimised(p)
    assert skip == ["roi_head.cross_attention_layer_og.att.in_proj_weight",
                    "roi_head.cross_attention_layer_og.att.in_proj_bias"]
    a = AdamOneCycle.from_config(p, CFG, 6, skip=skip)
    b = AdamOneCycle.from_config(q, CFG, 6)
    infos = _train(a, p, np.random.default_rng(3), 4)
    infos_b = _train(b, q, np.random.default_rng(3), 4)
    for k in skip:
        np.testing.assert_array_equal(p[k], model()[k])  # neither decayed nor stepped
        assert k not in a.adam.steps and not np.array_equal(q[k], model()[k])
    # the skipped gradients still count in the clipping norm (torch clips over model.parameters())
    assert [i["grad_norm"] for i in infos] == [i["grad_norm"] for i in infos_b]
    for k in p:
        if k not in skip:
            np.testing.assert_array_equal(p[k], q[k])
    # the skip list travels with the optimiser state
    meta = json.loads(json.dumps(a.state_json()))
    fresh = AdamOneCycle(model(), 6)
    fresh.load_state(a.state_arrays(), meta)
    assert fresh.adam.skip == frozenset(skip)
    with pytest.raises(InputError, match="skip"):
        Adam(p, skip=["conv.1.running_mean"])
    with pytest.raises(InputError, match="skip"):
        Adam(p, skip="conv.0.weight")
