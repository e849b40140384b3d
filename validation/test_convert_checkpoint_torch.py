"""`cmfiou-ref convert-checkpoint` on tiny upstream-style checkpoints written by torch.save.

Model: exact (the conversion copies and permutes tensors; no arithmetic)."""

import os

import numpy as np
import pytest

from cmfiou_ref.cli import main
from cmfiou_ref.nn.params import Params
from cmfiou_ref.train.checkpoint import load_checkpoint, restore_checkpoint, save_checkpoint
from validation._refs import require

REFERENCE = "torch"


def _fake_state(torch, native: bool):
    g = torch.Generator().manual_seed(0)
    v2 = torch.randn(16, 3, 3, 3, 4, generator=g, dtype=torch.float64)  # (Co, kz, ky, kx, Ci)
    sub = torch.randn(16, 3, 3, 3, 16, generator=g, dtype=torch.float64)  # Ci == Co: BN cannot decide
    img = torch.randn(8, 3, 3, 5, generator=g, dtype=torch.float64)  # 2-D sparse (Co, ku, kv, Ci)
    sd = {
        "backbone_3d.conv_input.0.weight": v2.permute(1, 2, 3, 4, 0).contiguous() if native else v2,
        "backbone_3d.conv_input.1.weight": torch.ones(16, dtype=torch.float64),
        "backbone_3d.conv_input.1.bias": torch.zeros(16, dtype=torch.float64),
        "backbone_3d.conv_input.1.running_mean": torch.zeros(16, dtype=torch.float64),
        "backbone_3d.conv_input.1.running_var": torch.ones(16, dtype=torch.float64),
        "backbone_3d.conv_input.1.num_batches_tracked": torch.tensor(7, dtype=torch.int64),
        "backbone_3d.conv1.0.conv1.weight": sub.permute(1, 2, 3, 4, 0).contiguous() if native else sub,
        "backbone_3d.conv1.0.bn1.running_mean": torch.zeros(16, dtype=torch.float64),
        "backbone_3d.vir_conv1.d2_conv1.0.weight": img.permute(1, 2, 3, 0).contiguous() if native else img,
        "backbone_3d.vir_conv1.d2_conv1.1.running_mean": torch.zeros(8, dtype=torch.float64),
        "backbone_2d.blocks.0.1.weight": torch.randn(4, 6, 3, 3, generator=g, dtype=torch.float64),
        "roi_head.cross_attention_layer_og.att.in_proj_weight": torch.randn(12, 4, generator=g, dtype=torch.float64),
        "global_step": torch.zeros(1, dtype=torch.int64),
    }
    expected = {"backbone_3d.conv_input.0.weight": v2.numpy(), "backbone_3d.conv1.0.conv1.weight": sub.numpy(),
                "backbone_3d.vir_conv1.d2_conv1.0.weight": img.numpy()}
    return sd, expected


@pytest.mark.parametrize("native", [False, True])
def test_convert_upstream_checkpoint(tmp_path, native, capsys, xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    sd, expected = _fake_state(torch, native)
    src = tmp_path / "checkpoint_epoch_20.pth"
    torch.save({"model_state": sd, "optimizer_state": None, "epoch": 20, "it": 1234, "version": "pcdet+0.6.0"},
               str(src), _use_new_zipfile_serialization=False)  # the legacy format OpenPCDet writes
    out = tmp_path / "out.npz"
    assert main(["convert-checkpoint", str(src), str(out)]) == 0
    ck = load_checkpoint(str(out))
    assert list(ck.params) == list(sd)
    assert ck.header["epoch"] == 20 and ck.header["iteration"] == 1234
    assert ck.header["source"]["upstream_version"] == "pcdet+0.6.0"
    for k, t in sd.items():
        want = expected.get(k, t.numpy())
        xcheck.exact(k, ck.params[k], want, "exact: a copy / permutation")
        assert ck.params[k].dtype == want.dtype
    permuted = set(ck.header["source"]["permuted"])
    if native:
        assert permuted == set(expected)
    else:
        assert permuted == set()
    assert ck.params["backbone_3d.conv_input.1.num_batches_tracked"].shape == ()
    assert "permuted" in capsys.readouterr().out


def test_convert_with_template_settles_layouts_and_refuses_misfits(tmp_path):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    sd, expected = _fake_state(torch, native=True)
    src = tmp_path / "in.pth"
    torch.save({"model_state": sd, "epoch": 3, "it": 9}, str(src))
    template = tmp_path / "template.npz"
    p = Params()
    for k, t in sd.items():
        a = expected.get(k, t.numpy())
        p.add(k, np.zeros_like(a), trainable=a.dtype.kind == "f")
    save_checkpoint(str(template), p)
    out = tmp_path / "out.npz"
    assert main(["convert-checkpoint", str(src), str(out), "--like", str(template)]) == 0
    restore_checkpoint(str(out), p)  # names and shapes fit the model exactly
    for k, a in expected.items():
        np.testing.assert_array_equal(p[k], a)
    # a template with an extra key: refused, the key named
    p.add("roi_head.extra.weight", np.zeros(3))
    save_checkpoint(str(template), p)
    assert main(["convert-checkpoint", str(src), str(tmp_path / "o2.npz"), "--like", str(template)]) == 2


def test_convert_refuses_pickled_code_and_garbage(tmp_path, capsys):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    # a checkpoint holding an arbitrary Python object: weights_only=True refuses to unpickle it
    bad = tmp_path / "evil.pth"
    torch.save({"model_state": {"w": torch.zeros(2)}, "payload": _Marker()}, str(bad))
    assert main(["convert-checkpoint", str(bad), str(tmp_path / "o.npz")]) == 2
    assert "weights_only" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "o.npz")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    assert main(["convert-checkpoint", str(junk), str(tmp_path / "o.npz")]) == 2
    assert "junk.pth" in capsys.readouterr().err
    assert main(["convert-checkpoint", str(tmp_path / "missing.pth"), str(tmp_path / "o.npz")]) == 2


class _Marker:
    """Any non-tensor class: torch.load(weights_only=True) must refuse to rebuild it."""
