"""The vfe stage (MeanVFE with the point encoding) and the map_to_bev_module stage (HeightCompression):
worked examples, the stage contract, and float64 gradient checks."""

import numpy as np
import pytest

from cmfiou_ref.checks import InputError
from cmfiou_ref.models.map_to_bev import HeightCompression
from cmfiou_ref.models.vfe import MeanVFE
from cmfiou_ref.nn.params import Params
from cmfiou_ref.nn.sparse import SparseTensor
from cmfiou_ref.testing import gradcheck
from cmfiou_ref.testing.kinks import max_gaps

RELEASED_COLUMNS = [0, 1, 2, 5, 6, 7, 3, 4]  # x y z r g b u v of [x y z u v r g b tag]


def _vfe(columns=None, mode="max", use_mm=True, dtype=np.float64):
    info = {"num_rawpoint_features": 9 if columns is None else len(columns), "num_src_point_features": 9,
            "point_feature_columns": list(range(9)) if columns is None else columns, "use_mm": use_mm}
    return MeanVFE({"NAME": "MeanVFE", "MODEL": mode}, Params().scope("vfe"), info,
                   rng=np.random.default_rng(0), dtype=dtype)


def _voxels(rng, V, P, n=None, dtype=np.float64):
    num = rng.integers(1, P + 1, size=V).astype(np.int32) if n is None else np.asarray(n, np.int32)
    vox = rng.standard_normal((V, P, 9))
    vox[np.arange(P)[None, :] >= num[:, None]] = 0.0
    return vox.astype(dtype), num


def test_worked_example_released_encoding():
    # one raw voxel of two points in our layout [x y z u v r g b tag]; the released encoding keeps
    # x y z r g b u v, so the 'max' channel is v (0 for raw points, as upstream)
    vox = np.zeros((1, 3, 9))
    vox[0, 0] = [1, 2, 3, 0, 0, 0, 0, 0, 2]
    vox[0, 1] = [3, 4, 5, 0, 0, 0, 0, 0, 2]
    pseudo = np.zeros((1, 3, 9))
    pseudo[0, 0] = [1, 1, 1, 100, 50, 10, 20, 30, 1]
    pseudo[0, 1] = [3, 3, 3, 102, 40, 30, 40, 50, 1]
    stage = _vfe(RELEASED_COLUMNS)
    out, _ = stage.forward({"voxels": vox, "voxel_num_points": np.array([2]), "voxels_mm": pseudo,
                            "voxel_num_points_mm": np.array([2])}, training=False)
    np.testing.assert_array_equal(out["voxel_features"], [[2, 3, 4, 0, 0, 0, 0, 0]])
    # pseudo: plain mean, r g b u v in the encoding's order
    np.testing.assert_array_equal(out["voxel_features_mm"], [[2, 2, 2, 20, 30, 40, 101, 45]])
    assert stage.num_point_features == 8 and stage.last_channel_max


def test_worked_example_paper_encoding_keeps_the_tag_max():
    vox = np.zeros((1, 2, 9))
    vox[0, 0, :3], vox[0, 0, 8] = [0, 0, 0], 1.0
    vox[0, 1, :3], vox[0, 1, 8] = [2, 2, 2], 2.0
    stage = _vfe()
    out, _ = stage.forward({"voxels": vox, "voxel_num_points": np.array([2]), "voxels_mm": vox,
                            "voxel_num_points_mm": np.array([2])}, training=True)
    assert out["voxel_features"][0, 8] == 2.0 and out["voxel_features"][0, 0] == 1.0  # max of the tag
    assert out["voxel_features_mm"][0, 8] == 1.5  # the pseudo path: a plain mean
    mean_stage = _vfe(mode="mean")
    out, _ = mean_stage.forward({"voxels": vox, "voxel_num_points": np.array([2]), "voxels_mm": vox,
                                 "voxel_num_points_mm": np.array([2])}, training=True)
    assert out["voxel_features"][0, 8] == 1.5


def test_stage_contract_and_no_mutation():
    rng = np.random.default_rng(1)
    stage = _vfe(RELEASED_COLUMNS)
    vox, num = _voxels(rng, 6, 4)
    vm, nm = _voxels(rng, 5, 4)
    batch = {"voxels": vox, "voxel_num_points": num, "voxels_mm": vm, "voxel_num_points_mm": nm, "other": 1}
    keep = {k: np.copy(v) for k, v in batch.items()}
    inputs = stage.take_inputs(batch)
    assert set(inputs) == set(stage.reads)
    out, cache = stage.forward(inputs, training=True)
    stage.check_outputs(out)
    for k, v in keep.items():
        np.testing.assert_array_equal(batch[k], v)
    assert out["voxel_features"].shape == (6, 8) and out["voxel_features"].dtype == np.float64
    # backward: absent keys give no gradient there; padding slots and unused columns get zero
    g = stage.backward({"voxel_features": np.ones((6, 8))}, cache)
    assert set(g) == {"voxels"} and g["voxels"].shape == (6, 4, 9)
    assert np.all(g["voxels"][:, :, 8] == 0)  # the tag is not among the released features
    pad = np.arange(4)[None, :] >= num[:, None]
    assert np.all(g["voxels"][pad] == 0)
    assert stage.backward({}, cache) == {}
    raw_only = _vfe(use_mm=False)
    assert raw_only.reads == ("voxels", "voxel_num_points") and raw_only.writes == ("voxel_features",)


def test_bad_inputs():
    stage = _vfe(RELEASED_COLUMNS)
    with pytest.raises(InputError, match="voxels: expected 9 point columns"):
        stage.forward({"voxels": np.zeros((2, 3, 8)), "voxel_num_points": np.ones(2, np.int32),
                       "voxels_mm": np.zeros((2, 3, 9)), "voxel_num_points_mm": np.ones(2, np.int32)}, True)
    with pytest.raises(InputError, match="missing the key"):
        stage.take_inputs({"voxels": np.zeros((2, 3, 9))})
    with pytest.raises(InputError, match="VFE.MODEL"):
        _vfe(mode="median")


def test_float32_inputs_feed_a_float64_model():
    rng = np.random.default_rng(2)
    vox, num = _voxels(rng, 4, 3, dtype=np.float32)
    stage = _vfe()
    out, _ = stage.forward({"voxels": vox, "voxel_num_points": num, "voxels_mm": vox, "voxel_num_points_mm": num}, True)
    assert out["voxel_features"].dtype == np.float64
    s32 = _vfe(dtype=np.float32)
    out32, _ = s32.forward({"voxels": vox, "voxel_num_points": num, "voxels_mm": vox, "voxel_num_points_mm": num}, True)
    assert out32["voxel_features"].dtype == np.float32
    np.testing.assert_allclose(out32["voxel_features"], out["voxel_features"], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("columns", [None, RELEASED_COLUMNS])
def test_vfe_gradcheck_full(columns):
    rng = np.random.default_rng(3)
    vox, num = _voxels(rng, 5, 3, n=[1, 2, 3, 3, 2])
    vm, nm = _voxels(rng, 4, 3, n=[3, 1, 2, 3])
    stage = _vfe(columns)
    last = stage.columns[-1]
    # the raw 'max' channel is a kink where two valid slots tie: keep the gap far wider than the step
    valid = np.arange(3)[None, :] < num[:, None]
    gaps = max_gaps(np.where(valid, vox[:, :, last], -np.inf), axis=1)
    assert np.all(gaps[num > 1] > 1e-3)

    def fwd(inp):
        out, _ = stage.forward({"voxels": inp["voxels"], "voxel_num_points": num, "voxels_mm": inp["voxels_mm"],
                                "voxel_num_points_mm": nm}, True)
        return out

    def bwd(inp, d):
        _, cache = stage.forward({"voxels": inp["voxels"], "voxel_num_points": num, "voxels_mm": inp["voxels_mm"],
                                  "voxel_num_points_mm": nm}, True)
        return stage.backward(d, cache)

    gradcheck(fwd, bwd, {"voxels": vox, "voxels_mm": vm}, ["voxels", "voxels_mm"], mode="full")


# ---------------------------------------------------------------------------------------------
# HeightCompression


def _sparse(rng, B=2, C=3, D=2, H=4, W=5, V=11, dtype=np.float64):
    flat = rng.choice(B * D * H * W, size=V, replace=False)
    b, z, y, x = np.unravel_index(flat, (B, D, H, W))
    idx = np.stack([b, z, y, x], axis=1).astype(np.int32)
    return SparseTensor(rng.standard_normal((V, C)).astype(dtype), idx, (D, H, W), B)


def _hc(n_bev, dtype=np.float64):
    return HeightCompression({"NAME": "HeightCompression", "NUM_BEV_FEATURES": n_bev}, Params().scope("m"), {},
                             rng=np.random.default_rng(0), dtype=dtype)


def test_height_compression_worked_example():
    # one site at (b 0, z 1, y 2, x 3) with features [10, 20]; D = 2: channel c * D + z
    x = SparseTensor(np.array([[10.0, 20.0]]), np.array([[0, 1, 2, 3]], np.int32), (2, 4, 5), 1)
    stage = _hc(4)
    out, cache = stage.forward({"encoded_spconv_tensor": x, "encoded_spconv_tensor_stride": 8}, False)
    stage.check_outputs(out)
    bev = out["spatial_features"]
    assert bev.shape == (1, 4, 4, 5) and out["spatial_features_stride"] == 8
    assert bev[0, 1, 2, 3] == 10.0 and bev[0, 3, 2, 3] == 20.0 and np.count_nonzero(bev) == 2
    g = stage.backward({"spatial_features": np.arange(80.0).reshape(1, 4, 4, 5)}, cache)
    np.testing.assert_array_equal(g["encoded_spconv_tensor"], [[1 * 20 + 13, 3 * 20 + 13]])
    assert stage.backward({}, cache) == {}


def test_height_compression_checks_the_channels():
    x = _sparse(np.random.default_rng(4))
    with pytest.raises(InputError, match="NUM_BEV_FEATURES is 5"):
        _hc(5).forward({"encoded_spconv_tensor": x, "encoded_spconv_tensor_stride": 8}, False)
    with pytest.raises(InputError, match="3-D SparseTensor"):
        _hc(6).forward({"encoded_spconv_tensor": np.zeros((2, 3)), "encoded_spconv_tensor_stride": 8}, False)


def test_height_compression_gradcheck_full():
    rng = np.random.default_rng(5)
    x = _sparse(rng, B=2, C=2, D=2, H=3, W=3, V=7)
    stage = _hc(4)

    def run(f):
        return stage.forward({"encoded_spconv_tensor": x.replace_feature(f), "encoded_spconv_tensor_stride": 8}, True)

    gradcheck(lambda inp: {"spatial_features": run(inp["features"])[0]["spatial_features"]},
              lambda inp, d: {"features": stage.backward(d, run(inp["features"])[1])["encoded_spconv_tensor"]},
              {"features": x.features}, ["features"], mode="full")
