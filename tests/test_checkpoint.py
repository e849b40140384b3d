import io
import os
import struct
import sys
import zipfile

import numpy as np
import pytest

import cmfiou_ref.npz as npz_mod
from cmfiou_ref.checks import InputError
from cmfiou_ref.cli import main
from cmfiou_ref.commands.convert_checkpoint import convert_state_dict, map_spconv_layout
from cmfiou_ref.nn import init
from cmfiou_ref.nn.params import Params
from cmfiou_ref.npz import NpzFormatError, load_npz
from cmfiou_ref.train.checkpoint import (CheckpointError, load_checkpoint, restore_checkpoint, rng_state,
                                         save_checkpoint, set_rng_state)
from cmfiou_ref.train.optim import AdamOneCycle


def _model(seed=0):
    rng = np.random.default_rng(seed)
    p = Params()
    p.add("backbone_3d.conv_input.0.weight", init.kaiming_normal(rng, (4, 3, 3, 3, 2), "spconv"))
    p.scope("backbone_3d.conv_input").batchnorm("1", 4)
    p.add("dense_head.conv_cls.weight", init.normal(rng, (3, 4, 1, 1), 0.01, dtype=np.float32))
    p.add("dense_head.conv_cls.bias", init.prior_bias(3, dtype=np.float32))
    p.add("global_step", np.zeros(1, np.int64), trainable=False)
    return p


def _train(p, opt, rng, steps):
    for _ in range(steps):
        p.zero_grad()
        for k in p.trainable_names():
            p.accumulate_grad(k, rng.standard_normal(p[k].shape).astype(p[k].dtype))
        opt.step()
    p["backbone_3d.conv_input.1.num_batches_tracked"][...] += steps
    p["backbone_3d.conv_input.1.running_mean"][...] = rng.standard_normal(4)


@pytest.fixture
def trained(tmp_path):
    p = _model()
    opt = AdamOneCycle(p, 20)
    rng = np.random.default_rng(11)
    _train(p, opt, rng, 6)
    path = str(tmp_path / "ck.npz")
    cfg = {"OPTIMIZATION": {"LR": 0.01, "MOMS": [0.95, 0.85]}, "name": "tiny"}
    sha = save_checkpoint(path, p, opt, config=cfg, epoch=2, iteration=6, rng=rng, extra={"note": "x"})
    return p, opt, rng, path, sha, cfg


def test_round_trip_is_bit_exact(trained):
    p, opt, rng, path, sha, cfg = trained
    assert len(sha) == 64 and npz_mod.sha256_file(path) == sha
    ck = load_checkpoint(path)
    h = ck.header
    assert h["config"] == cfg and h["epoch"] == 2 and h["iteration"] == 6 and h["extra"] == {"note": "x"}
    assert set(h["versions"]) == {"python", "numpy", "numba", "cmfiou_ref"}
    assert list(ck.params) == p.names()
    q = _model(seed=99)  # different values, same names and shapes
    opt2 = AdamOneCycle(q, 20)
    rng2 = np.random.default_rng(0)
    restore_checkpoint(path, q, opt2, rng2)
    for k in p:
        assert q[k].dtype == p[k].dtype and q[k].shape == p[k].shape
        assert q[k].tobytes() == p[k].tobytes(), k
    assert q["backbone_3d.conv_input.1.num_batches_tracked"].shape == ()
    assert q["backbone_3d.conv_input.1.num_batches_tracked"] == 6
    for k, a in opt.state_arrays().items():
        assert opt2.state_arrays()[k].tobytes() == a.tobytes()
    assert opt2.state_json() == opt.state_json()
    assert rng2.bit_generator.state == rng.bit_generator.state
    # training continues identically
    _train(p, opt, rng, 4)
    _train(q, opt2, rng2, 4)
    for k in p:
        assert q[k].tobytes() == p[k].tobytes(), k


def test_same_state_gives_the_same_bytes(trained, tmp_path):
    p, opt, rng, path, sha, cfg = trained
    ck = load_checkpoint(path)
    rng_copy = np.random.default_rng()
    set_rng_state(rng_copy, ck.header["rng"])
    sha2 = save_checkpoint(str(tmp_path / "again.npz"), p, opt, config=cfg, epoch=2, iteration=6, rng=rng_copy,
                           extra={"note": "x"})
    assert sha2 == sha


def test_refuses_a_checkpoint_that_does_not_fit_and_changes_nothing(trained):
    _, _, _, path, _, _ = trained
    q = Params()
    q.add("backbone_3d.conv_input.0.weight", np.zeros((4, 3, 3, 3, 3)))  # Ci 3 instead of 2
    q.add("dense_head.conv_box.weight", np.zeros(2))
    with pytest.raises(CheckpointError) as e:
        restore_checkpoint(path, q)
    msg = str(e.value)
    assert path in msg
    assert ("shape mismatch for 'backbone_3d.conv_input.0.weight': checkpoint (4, 3, 3, 3, 2), "
            "model (4, 3, 3, 3, 3)") in msg
    assert "missing key 'dense_head.conv_box.weight'" in msg
    assert "unexpected key 'dense_head.conv_cls.bias'" in msg
    assert np.all(q["backbone_3d.conv_input.0.weight"] == 0)


def test_refuses_optimizer_or_rng_that_does_not_fit(trained):
    p, _, _, path, _, _ = trained
    q = _model(seed=5)
    before = q.state_dict()
    with pytest.raises(CheckpointError, match="optimiser state does not fit.*schedule"):
        restore_checkpoint(path, q, AdamOneCycle(q, 21))
    with pytest.raises(CheckpointError, match="RNG state is 'PCG64'"):
        restore_checkpoint(path, q, rng=np.random.Generator(np.random.MT19937(0)))
    for k, v in before.items():
        assert q[k].tobytes() == v.tobytes()  # nothing restored on refusal


def test_truncated_file_gives_a_clear_error(trained, tmp_path):
    _, _, _, path, _, _ = trained
    data = open(path, "rb").read()
    for cut in (10, len(data) // 2, len(data) - 30):
        bad = tmp_path / f"cut{cut}.npz"
        bad.write_bytes(data[:cut])
        with pytest.raises((NpzFormatError, CheckpointError), match=str(bad)):
            load_checkpoint(str(bad))


def test_flipped_byte_gives_a_clear_error(trained, tmp_path):
    _, _, _, path, _, _ = trained
    data = open(path, "rb").read()
    entries = zipfile.ZipFile(io.BytesIO(data)).infolist()
    assert {e.filename for e in entries} >= {"header.npy", "param/global_step.npy"}
    for entry in entries:
        # the last byte of the stored entry: array data (or the header's JSON text)
        name_len, extra_len = struct.unpack("<HH", data[entry.header_offset + 26:entry.header_offset + 30])
        pos = entry.header_offset + 30 + name_len + extra_len + entry.compress_size - 1
        d = bytearray(data)
        d[pos] ^= 0x01
        bad = tmp_path / ("flip_" + entry.filename.replace("/", "_"))
        bad.write_bytes(bytes(d))
        with pytest.raises((NpzFormatError, CheckpointError), match=str(bad)) as e:
            load_checkpoint(str(bad))
        assert "CRC" in str(e.value) or "checksum" in str(e.value) or "header" in str(e.value)


def test_consistently_rewritten_tampered_file_fails_the_checksum(trained, tmp_path):
    _, _, _, path, _, _ = trained
    arrays = load_npz(path)
    arrays["param/dense_head.conv_cls.bias"] = arrays["param/dense_head.conv_cls.bias"] + np.float32(1)
    bad = tmp_path / "tampered.npz"
    npz_mod.save_npz(str(bad), arrays)  # a valid zip with valid CRCs, old header
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(str(bad))
    arrays = load_npz(path)
    del arrays["header"]
    npz_mod.save_npz(str(bad), arrays)
    with pytest.raises(CheckpointError, match="no 'header'"):
        load_checkpoint(str(bad))
    npz_mod.save_npz(str(bad), {"header": np.frombuffer(b"{not json", np.uint8)})
    with pytest.raises(CheckpointError, match="unreadable checkpoint header"):
        load_checkpoint(str(bad))


@pytest.mark.parametrize("where", ["replace", "fsync"])
def test_crash_mid_write_keeps_the_previous_checkpoint(trained, monkeypatch, where):
    p, opt, rng, path, sha, _ = trained
    before = open(path, "rb").read()
    folder = os.path.dirname(path)
    files_before = sorted(os.listdir(folder))
    _train(p, opt, rng, 2)  # new state to write

    def boom(*a, **k):
        raise OSError("simulated crash")

    monkeypatch.setattr(npz_mod.os, where, boom)
    with pytest.raises(OSError, match="simulated crash"):
        save_checkpoint(path, p, opt, epoch=3, iteration=8, rng=rng)
    monkeypatch.undo()
    assert open(path, "rb").read() == before
    assert sorted(os.listdir(folder)) == files_before  # no temporary file left behind
    assert load_checkpoint(path).header["iteration"] == 6


def test_no_unpickling_anywhere(tmp_path):
    # an npz holding an object array (a pickle) is refused, never unpickled
    bad = tmp_path / "obj.npz"
    np.savez(bad, header=np.array([{"a": 1}], dtype=object))
    with pytest.raises(NpzFormatError, match="obj.npz"):
        load_checkpoint(str(bad))
    with pytest.raises(InputError, match="object array"):
        save_checkpoint(str(tmp_path / "o.npz"), {"w": np.array([None], dtype=object)})
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for rel in ("cmfiou_ref/train/checkpoint.py", "cmfiou_ref/npz.py", "cmfiou_ref/commands/convert_checkpoint.py"):
        src = open(os.path.join(here, rel)).read()
        assert "import pickle" not in src and "allow_pickle=True" not in src, rel
    assert "weights_only=True" in open(os.path.join(here, "cmfiou_ref/commands/convert_checkpoint.py")).read()


def test_header_must_be_json_and_params_plain(tmp_path):
    with pytest.raises(InputError, match="plain JSON"):
        save_checkpoint(str(tmp_path / "a.npz"), {"w": np.zeros(2)}, config={"x": np.zeros(2)})
    with pytest.raises(InputError, match="must not contain '/'"):
        save_checkpoint(str(tmp_path / "a.npz"), {"a/b": np.zeros(2)})
    with pytest.raises(InputError, match="params"):
        save_checkpoint(str(tmp_path / "a.npz"), [np.zeros(2)])
    assert not os.path.exists(tmp_path / "a.npz")


def test_rng_state_round_trip_for_other_bit_generators():
    for bg in (np.random.PCG64DXSM(3), np.random.Philox(3), np.random.MT19937(3)):
        rng = np.random.Generator(bg)
        rng.standard_normal(5)
        import json
        state = json.loads(json.dumps(rng_state(rng)))
        other = np.random.Generator(type(bg)(0))
        set_rng_state(other, state)
        np.testing.assert_array_equal(other.standard_normal(7), rng.standard_normal(7))
    with pytest.raises(InputError, match="rng"):
        set_rng_state(np.random.Generator(np.random.PCG64()), {"bit_generator": "MT19937"})


# ---- the converter's layout rule (numpy only; the torch round trip is in validation/) --------------

def test_spconv_layout_rule():
    rng = np.random.default_rng(0)
    v2 = rng.standard_normal((16, 3, 3, 3, 4))  # (Co, kz, ky, kx, Ci)
    native = v2.transpose(1, 2, 3, 4, 0)  # (kz, ky, kx, Ci, Co)
    state = {"backbone_3d.conv_input.1.running_mean": np.zeros(16)}
    name = "backbone_3d.conv_input.0.weight"
    w, d = map_spconv_layout(name, v2, state)
    assert d == "kept" and w is v2
    w, d = map_spconv_layout(name, native, state)
    assert d == "permuted"
    np.testing.assert_array_equal(w, v2)
    # Ci == Co: the BN cannot decide, the kernel does
    sq = rng.standard_normal((16, 3, 3, 3, 16))
    st2 = {"backbone_3d.conv1.0.bn1.running_mean": np.zeros(16)}
    assert map_spconv_layout("backbone_3d.conv1.0.conv1.weight", sq, st2)[1] == "kept"
    w, d = map_spconv_layout("backbone_3d.conv1.0.conv1.weight", sq.transpose(1, 2, 3, 4, 0), st2)
    assert d == "permuted"
    np.testing.assert_array_equal(w, sq)
    # a strided conv_out-like (3, 1, 1) kernel, no BN known
    k311 = rng.standard_normal((8, 3, 1, 1, 8))
    assert map_spconv_layout("backbone_3d.conv_out.0.weight", k311, {})[1] == "kept"
    # fully symmetric small shape: ambiguous, kept
    assert map_spconv_layout("backbone_3d.x.0.weight", rng.standard_normal((3, 3, 3, 3, 3)), {})[1] == "ambiguous"
    # dense convs outside backbone_3d are never touched
    dense = rng.standard_normal((4, 6, 3, 3))
    assert map_spconv_layout("backbone_2d.blocks.0.1.weight", dense, {})[1] == "dense"
    # with a template: shapes decide, misfits are named
    w, d = map_spconv_layout(name, native, {}, expected_shape=(16, 3, 3, 3, 4))
    assert d == "permuted"
    np.testing.assert_array_equal(w, v2)
    with pytest.raises(ValueError, match=name):
        map_spconv_layout(name, v2, {}, expected_shape=(16, 3, 3, 3, 5))
    with pytest.raises(ValueError, match="missing key 'b'"):
        convert_state_dict({"a": np.zeros(1)}, template={"a": np.zeros(1), "b": np.zeros(1)})


def test_convert_command_without_torch(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ImportError
    assert main(["convert-checkpoint", str(tmp_path / "a.pth"), str(tmp_path / "b.npz")]) == 2
    assert "needs torch" in capsys.readouterr().err


def test_consistently_rewritten_header_fails_the_header_checksum(trained, tmp_path):
    import json

    _, _, _, path, _, _ = trained
    for key, edit in (("iteration", lambda h: h.__setitem__("iteration", 999)),
                      ("optimiser lr", lambda h: h["optimizer"]["adam"].__setitem__("lr", 5.0)),
                      ("optimiser steps", lambda h: h["optimizer"]["adam"].__setitem__("steps", [1])),
                      ("rng", lambda h: h["rng"]["state"].__setitem__("state", 1)),
                      ("config", lambda h: h.__setitem__("config", {"name": "other"}))):
        arrays = load_npz(path)
        header = json.loads(arrays["header"].tobytes())
        edit(header)
        arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), np.uint8)
        bad = tmp_path / "hdr.npz"
        npz_mod.save_npz(str(bad), arrays)  # valid zip, valid CRCs, arrays untouched
        q = _model(seed=3)
        opt = AdamOneCycle(q, 20)
        before = q.state_dict()
        with pytest.raises(CheckpointError, match="header checksum mismatch"):
            restore_checkpoint(str(bad), q, opt, np.random.default_rng(0))
        assert opt.iteration == 0 and opt.adam.steps == {}, key
        for k, v in before.items():
            assert q[k].tobytes() == v.tobytes(), key


def test_refused_optimiser_state_changes_nothing(trained):
    import copy

    p, opt, _, _, _, _ = trained
    arrays, meta = opt.state_arrays(), opt.state_json()
    for edit in (lambda m: m.pop("iteration"), lambda m: m["adam"].__setitem__("lr", "x"),
                 lambda m: m["adam"].__setitem__("steps", [1]), lambda m: m.__setitem__("iteration", 10 ** 6)):
        m = copy.deepcopy(meta)
        edit(m)
        fresh = AdamOneCycle(_model(seed=4), 20)
        with pytest.raises(InputError, match="optimizer state"):
            fresh.load_state(arrays, m)
        assert fresh.iteration == 0 and fresh.adam.steps == {} and fresh.adam.exp_avg == {}
