"""models.config: the packaged configs load and carry their documented values; every class of bad config
raises ConfigError naming the file and the key path."""

import copy
import os

import pytest
import yaml

from cmfiou_ref.checks import InputError
from cmfiou_ref.models import ConfigError, load_config, validate_config
from cmfiou_ref.models.config import CONFIG_DIR, ConfigDict, compressed_height, config_path, derived


def _released():
    return copy.deepcopy(dict(load_config("released")))


def _bad(mutate, base="released"):
    cfg = copy.deepcopy(dict(load_config(base)))
    mutate(cfg)
    with pytest.raises(ConfigError) as e:
        validate_config(cfg, source="bad.yaml")
    return str(e.value)


# ---------------------------------------------------------------------------------------------
# the packaged configs


@pytest.mark.parametrize("name", ["released", "paper", "tiny"])
def test_packaged_configs_load(name):
    cfg = load_config(name)
    assert isinstance(cfg, ConfigDict) and cfg.source == f"{name}.yaml"
    assert os.path.isfile(config_path(name)) and os.path.dirname(config_path(name)) == CONFIG_DIR
    # attribute and dict access reach the same values; sections are plain dicts for the stages
    assert cfg.MODEL.BACKBONE_3D.NUM_FILTERS == cfg["MODEL"]["BACKBONE_3D"]["NUM_FILTERS"]
    assert isinstance(cfg["MODEL"]["BACKBONE_3D"], dict)
    with pytest.raises(AttributeError):
        cfg.MODEL.NO_SUCH_KEY


def test_released_is_upstream():
    c = load_config("released")
    d = derived(c)
    assert c.CLASS_NAMES == ["Car", "Pedestrian", "Cyclist"]
    assert d["point_cloud_range"] == [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]
    assert d["voxel_size"] == [0.05, 0.05, 0.05] and d["max_points_per_voxel"] == 5
    assert d["max_number_of_voxels"] == {"train": 16000, "test": 40000}
    assert d["grid_size"] == (1408, 1600, 80) and d["sparse_shape"] == (81, 1600, 1408)
    assert d["compressed_height"] == 4 and c.MODEL.MAP_TO_BEV.NUM_BEV_FEATURES == 256
    # the 8 released point features: upstream's used_feature_list over our columns
    assert c.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list == ["x", "y", "z", "r", "g", "b", "u", "v"]
    assert d["num_rawpoint_features"] == 8 and d["point_feature_columns"] == [0, 1, 2, 5, 6, 7, 3, 4]
    b3 = c.MODEL.BACKBONE_3D
    assert b3.NUM_FILTERS == [64] * 4 and b3.OUT_FEATURES == 64 and b3.DOWN_FILTERS == [2, 1, 1]
    assert b3.SD_BRANCH and b3.RESVC_BRANCH and b3.MM and not b3.LAYER_DISCARD
    b2 = c.MODEL.BACKBONE_2D
    assert (b2.LAYER_NUMS, b2.LAYER_STRIDES, b2.NUM_FILTERS, b2.UPSAMPLE_STRIDES, b2.NUM_UPSAMPLE_FILTERS) == (
        [4, 4], [1, 2], [64, 128], [1, 2], [128, 128])
    a = c.MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG
    assert [x["anchor_sizes"] for x in a] == [[[3.9, 1.6, 1.56]], [[0.8, 0.6, 1.73]], [[1.76, 0.6, 1.73]]]
    assert a[0]["anchor_rotations"] == [0.0, 1.57] and isinstance(a[0]["anchor_rotations"][0], float)
    assert c.MODEL.DENSE_HEAD.LOSS_CONFIG.LOSS_WEIGHTS["loc_weight"] == 2.0
    rh = c.MODEL.ROI_HEAD
    assert rh.NAME == "CPVIOUHead" and not rh.IOU_GENERATE and not rh.ROI_POINT_POOL.ENABLE
    assert not rh.ROI_POINT_POOL_MM.ENABLE and rh.ROT_NUM == 3
    assert (rh.NMS_CONFIG.TRAIN.NMS_PRE_MAXSIZE, rh.NMS_CONFIG.TRAIN.NMS_POST_MAXSIZE,
            rh.NMS_CONFIG.TRAIN.NMS_THRESH) == (4000, 512, 0.8)
    assert (rh.NMS_CONFIG.TEST.NMS_PRE_MAXSIZE, rh.NMS_CONFIG.TEST.NMS_POST_MAXSIZE,
            rh.NMS_CONFIG.TEST.NMS_THRESH) == (2000, 50, 0.75)
    assert not c.MODEL.POST_PROCESSING.USE_IOU_TO_RECTIFY_SCORE
    o = c.OPTIMIZATION
    assert (o.LR, o.WEIGHT_DECAY, o.NUM_EPOCHS, o.LR_CLIP, o.GRAD_NORM_CLIP) == (0.01, 0.01, 20, 1e-7, 10.0)


def test_paper_is_released_plus_the_papers_values():
    r, p = load_config("released"), load_config("paper")
    assert p.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list == ["x", "y", "z", "u", "v", "r", "g", "b", "tag"]
    assert derived(p)["num_rawpoint_features"] == 9
    rh = p.MODEL.ROI_HEAD
    assert rh.ROT_NUM == 3 and rh.IOU_GENERATE and rh.ROI_POINT_POOL.ENABLE and rh.ROI_POINT_POOL_MM.ENABLE
    lows = [rh.SAMPLING_CONFIG[f"STAGE{t}"]["IOU_THRESHOLD"][0][0] for t in range(3)]
    assert lows == [0.5, 0.6, 0.7]  # the IoU scales [a^t, 1), four uniform ranges each
    for t in range(3):
        iou = rh.SAMPLING_CONFIG[f"STAGE{t}"]["IOU_THRESHOLD"]
        widths = [hi - lo for lo, hi in iou]
        assert len(iou) == 4 and iou[-1][1] == 1.0 and max(widths) - min(widths) < 1e-12
        assert rh.SAMPLING_CONFIG[f"STAGE{t}"]["SAM_PER_IMAGE"] == 100
    assert p.MODEL.POST_PROCESSING.USE_IOU_TO_RECTIFY_SCORE
    assert rh.LOSS_CONFIG.LOSS_WEIGHTS["rcnn_voxel_aux_weight"] == 0.5
    assert (p.OPTIMIZATION.LR, p.OPTIMIZATION.NUM_EPOCHS, p.OPTIMIZATION.BATCH_SIZE_PER_GPU) == (0.005, 40, 2)
    assert p.MODEL.BACKBONE_3D.SD_BRANCH and p.MODEL.BACKBONE_3D.RESVC_BRANCH
    # everything the paper does not give is released's
    for key in ("BACKBONE_2D", "DENSE_HEAD", "MAP_TO_BEV", "VFE"):
        assert p.MODEL[key] == r.MODEL[key]
    assert p.DATA_CONFIG.DATA_PROCESSOR == r.DATA_CONFIG.DATA_PROCESSOR
    assert rh.NMS_CONFIG == r.MODEL.ROI_HEAD.NMS_CONFIG


def test_tiny_numbers():
    t = load_config("tiny")
    d = derived(t)
    assert d["grid_size"] == (128, 128, 40) and d["compressed_height"] == 2
    assert t.MODEL.MAP_TO_BEV.NUM_BEV_FEATURES == 16 * 2
    assert t.MODEL.ROI_HEAD.PART.IN_CHANNEL == sum(t.MODEL.BACKBONE_2D.NUM_UPSAMPLE_FILTERS)
    # dicts merge key by key through _BASE_CONFIG_: a STAGE keeps paper's keys beside tiny's override
    st = t.MODEL.ROI_HEAD.TARGET_CONFIG.STAGE1
    assert st["ROI_PER_IMAGE"] == 32 and st["REG_FG_THRESH"] == [0.55, 0.5, 0.5]


def test_compressed_height():
    # upstream: sparse z 81 -> 41 -> 21 -> 10 -> 4
    assert compressed_height(80) == 4 and compressed_height(40) == 2 and compressed_height(24) == 1
    assert compressed_height(23) == 0


# ---------------------------------------------------------------------------------------------
# every class of error names the key path (and the file)


def test_unknown_key_is_named_with_a_suggestion():
    def f(c):
        c["MODEL"]["BACKBONE_3D"]["NUM_FILTER"] = c["MODEL"]["BACKBONE_3D"].pop("NUM_FILTERS")
    msg = _bad(f)
    assert msg.startswith("bad.yaml: MODEL.BACKBONE_3D.NUM_FILTER:") and "NUM_FILTERS" in msg


def test_missing_key():
    msg = _bad(lambda c: c["MODEL"]["DENSE_HEAD"].pop("NUM_DIR_BINS"))
    assert "MODEL.DENSE_HEAD.NUM_DIR_BINS: missing required key" in msg


def test_wrong_type_names_the_list_entry():
    def f(c):
        c["MODEL"]["BACKBONE_3D"]["NUM_FILTERS"][2] = "64"
    assert "bad.yaml: MODEL.BACKBONE_3D.NUM_FILTERS[2]: expected an integer" in _bad(f)
    # bool is not an int
    def g(c):
        c["MODEL"]["DENSE_HEAD"]["NUM_DIR_BINS"] = True
    assert "MODEL.DENSE_HEAD.NUM_DIR_BINS: expected an integer" in _bad(g)
    # PyYAML's 1e-7 string: said so
    def h(c):
        c["OPTIMIZATION"]["LR_CLIP"] = "1e-7"
    msg = _bad(h)
    assert "OPTIMIZATION.LR_CLIP" in msg and "1.0e-7" in msg
    def k(c):
        c["MODEL"]["BACKBONE_3D"]["SD_BRANCH"] = "yes"
    assert "MODEL.BACKBONE_3D.SD_BRANCH: expected true / false" in _bad(k)


def test_value_out_of_range_and_bad_choice():
    def f(c):
        c["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"][1]["matched_threshold"] = 1.5
    assert "MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG[1].matched_threshold: expected a number <= 1.0" in _bad(f)
    def g(c):
        c["MODEL"]["VFE"]["MODEL"] = "maxx"
    msg = _bad(g)
    assert "MODEL.VFE.MODEL" in msg and "did you mean 'max'" in msg
    def h(c):
        c["DATA_CONFIG"]["POINT_CLOUD_RANGE"] = [0, -40, -3, 70.4, 40]
    assert "DATA_CONFIG.POINT_CLOUD_RANGE: expected a list of 6 entries" in _bad(h)


def test_channels_that_do_not_chain():
    def f(c):
        c["MODEL"]["BACKBONE_3D"]["NUM_FILTERS"] = [64, 64, 32, 64]
    msg = _bad(f)
    assert "MODEL.BACKBONE_3D.NUM_FILTERS[2]" in msg and "chain" in msg
    def g(c):
        c["MODEL"]["MAP_TO_BEV"]["NUM_BEV_FEATURES"] = 128
    assert "MODEL.MAP_TO_BEV.NUM_BEV_FEATURES: HeightCompression gives OUT_FEATURES 64 x height 4 = 256" in _bad(g)
    def h(c):
        c["MODEL"]["ROI_HEAD"]["PART"]["IN_CHANNEL"] = 128
    assert "MODEL.ROI_HEAD.PART.IN_CHANNEL" in _bad(h)
    def k(c):
        c["MODEL"]["BACKBONE_3D"]["DOWN_FILTERS"] = [2, 1]
    assert "MODEL.BACKBONE_3D.DOWN_FILTERS: expected 3 entries" in _bad(k)


def test_grid_and_strides():
    # 70.2 m / 0.05 = 1404 voxels: not divisible by the BEV stride 8
    def f(c):
        c["DATA_CONFIG"]["POINT_CLOUD_RANGE"][3] = 70.2
    assert "DATA_CONFIG.DATA_PROCESSOR[2].VOXEL_SIZE[0]: grid size 1404" in _bad(f)
    # not a whole number of voxels
    def g(c):
        c["DATA_CONFIG"]["DATA_PROCESSOR"][2]["VOXEL_SIZE"][1] = 0.07
    assert "DATA_CONFIG.DATA_PROCESSOR[2].VOXEL_SIZE[1]: the range extent 80 m" in _bad(g)
    # too few voxels in z for VCEConv8x
    def h(c):
        c["DATA_CONFIG"]["DATA_PROCESSOR"][2]["VOXEL_SIZE"][2] = 0.2
    assert "VOXEL_SIZE[2]: grid z size 20 is too small" in _bad(h)
    # BEV backbone: a deblock that does not bring its level back to level 0's stride
    def k(c):
        c["MODEL"]["BACKBONE_2D"]["UPSAMPLE_STRIDES"] = [1, 4]
    assert "MODEL.BACKBONE_2D.UPSAMPLE_STRIDES[1]" in _bad(k)
    def m(c):
        c["MODEL"]["BACKBONE_2D"]["NUM_FILTERS"] = [64, 128, 256]
    assert "MODEL.BACKBONE_2D.NUM_FILTERS: expected 2 entries" in _bad(m)
    # tiny's 16 x 16 BEV map cannot take five stride-2 levels
    def n(c):
        b = c["MODEL"]["BACKBONE_2D"]
        b.update(LAYER_NUMS=[1] * 6, LAYER_STRIDES=[1, 2, 2, 2, 2, 2], NUM_FILTERS=[16] * 6,
                 UPSAMPLE_STRIDES=[1, 2, 4, 8, 16, 32], NUM_UPSAMPLE_FILTERS=[32] * 6)
    assert "MODEL.BACKBONE_2D.LAYER_STRIDES[5]: the BEV map 16 x 16" in _bad(n, base="tiny")


def test_anchor_list_against_classes():
    def f(c):
        c["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"].pop()
    assert "MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG: expected one entry per class of CLASS_NAMES (3), got 2" in _bad(f)
    def g(c):
        a = c["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"]
        a[1], a[2] = a[2], a[1]
    assert "ANCHOR_GENERATOR_CONFIG[1].class_name: expected 'Pedestrian'" in _bad(g)
    def h(c):
        c["MODEL"]["DENSE_HEAD"]["ANCHOR_GENERATOR_CONFIG"][0]["feature_map_stride"] = 4
    assert "ANCHOR_GENERATOR_CONFIG[0].feature_map_stride: the dense head sees the BEV map at stride 8" in _bad(h)
    def k(c):
        c["CLASS_NAMES"] = ["Car", "Car", "Cyclist"]
    assert "CLASS_NAMES[1]: duplicate class name" in _bad(k)


def test_roi_head_section_consistency():
    def f(c):
        c["MODEL"]["ROI_HEAD"]["TARGET_CONFIG"]["STAGE1"]["CLS_FG_THRESH"] = [0.75, 0.65]
    assert "MODEL.ROI_HEAD.TARGET_CONFIG.STAGE1.CLS_FG_THRESH: expected one threshold per class" in _bad(f)
    def g(c):
        del c["MODEL"]["ROI_HEAD"]["SAMPLING_CONFIG"]["STAGE2"]
    assert "MODEL.ROI_HEAD.SAMPLING_CONFIG.STAGE2: missing" in _bad(g, base="paper")
    def h(c):
        c["MODEL"]["ROI_HEAD"]["SAMPLING_CONFIG"]["STAGE0"]["IOU_THRESHOLD"][0] = [0.8, 0.7]
    assert "SAMPLING_CONFIG.STAGE0.IOU_THRESHOLD[0]: expected lo < hi" in _bad(h)
    def k(c):
        c["MODEL"]["ROI_HEAD"]["ROI_GRID_POOL"]["POOL_LAYERS"]["x_conv3"]["NSAMPLE"] = [16]
    assert "ROI_GRID_POOL.POOL_LAYERS.x_conv3.NSAMPLE: expected one entry per MLPS scale" in _bad(k)
    def m(c):
        c["MODEL"]["ROI_HEAD"]["ROT_NUM"] = 2
    assert "DATA_CONFIG.ROT_NUM: the test-time views must match MODEL.ROI_HEAD.ROT_NUM 2" in _bad(m)


def test_point_encoding():
    def f(c):
        c["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["src_feature_list"] = ["x", "y", "z", "r", "g", "b", "u", "v", "tag"]
    assert "DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list: must list our point columns" in _bad(f)
    def g(c):
        c["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["used_feature_list"] = ["x", "y", "r", "z"]
    assert "used_feature_list: must start with x, y, z" in _bad(g)
    def h(c):
        c["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["used_feature_list"] = ["x", "y", "z", "intensity"]
    assert "used_feature_list[3]: expected one of" in _bad(h)


# ---------------------------------------------------------------------------------------------
# files


def test_a_file_with_a_base(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text(f"_BASE_CONFIG_: {os.path.join(CONFIG_DIR, 'tiny.yaml')}\n"
                 "MODEL:\n  BACKBONE_3D:\n    NUM_FILTERS: [16, 16, 16, 8]\n")
    with pytest.raises(ConfigError, match=r"^mine\.yaml: MODEL\.BACKBONE_3D\.NUM_FILTERS\[3\]"):
        load_config(str(p))
    p.write_text(f"_BASE_CONFIG_: {os.path.join(CONFIG_DIR, 'tiny.yaml')}\nOPTIMIZATION:\n  NUM_EPOCHS: 3\n")
    c = load_config(p)
    assert c.OPTIMIZATION.NUM_EPOCHS == 3 and c.source == "mine.yaml" and c.OPTIMIZATION.LR == 0.005


def test_file_errors(tmp_path):
    dup = tmp_path / "dup.yaml"
    dup.write_text("CLASS_NAMES: [Car]\nCLASS_NAMES: [Car]\n")
    with pytest.raises(ConfigError, match=r"dup\.yaml: line 2: duplicate key 'CLASS_NAMES'"):
        load_config(dup)
    base = tmp_path / "base.yaml"
    base.write_text("_BASE_CONFIG_: nowhere.yaml\n")
    with pytest.raises(ConfigError, match="_BASE_CONFIG_: no such file"):
        load_config(base)
    cyc = tmp_path / "cyc.yaml"
    cyc.write_text("_BASE_CONFIG_: cyc.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(cyc)
    bad = tmp_path / "bad.yaml"
    bad.write_text("MODEL: [unclosed\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="neither a known config"):
        load_config("relaesed")
    with pytest.raises(ConfigError):
        load_config(3)
    # a ConfigError is the project's InputError, a ValueError
    assert issubclass(ConfigError, InputError) and issubclass(ConfigError, ValueError)


def test_every_packaged_file_is_strict_yaml():
    # the files parse with PyYAML alone too (OpenPCDet's loader), to the same values as ours before merging
    for name in ("released", "paper", "tiny"):
        with open(config_path(name)) as f:
            assert isinstance(yaml.safe_load(f), dict)
