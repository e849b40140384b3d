"""Detector configs: YAML with OpenPCDet's keys, loaded and validated by `load_config(name_or_path)`.

Three configs ship as package data in cmfiou_ref/configs/ (each file's header says where its values
come from): `released` (upstream CMF-IOU.yaml), `paper` (the method as the paper describes it, on top
of released) and `tiny` (paper at small widths, coarse voxels and a smaller range). A file may start
from another with a top-level `_BASE_CONFIG_: <file>` (resolved beside the file, as OpenPCDet's
cfg_from_yaml_file does): dicts merge key by key, recursively; any other value (lists included)
replaces the base's.

Validation, when a config is loaded (every failure a `ConfigError`, a ValueError whose message names
the file and the key path, e.g. `tiny.yaml: MODEL.BACKBONE_3D.NUM_FILTERS[2]: ...`):
    - schema: every key known (an unknown key is an error, with the closest known key suggested), every
      required key present, every value of the right type (bool is not an int; PyYAML reads `1e-7`
      without a dot as a string, and the message says so), numbers within their ranges, enumerations
      among their choices; duplicate keys in one YAML mapping are an error too;
    - consistency: the voxel grid is a whole number of voxels on every axis, its x / y sizes divisible
      by the 3D backbone's BEV stride (8) and by the BEV backbone's strides; the z extent survives
      VCEConv8x's downsampling and MAP_TO_BEV.NUM_BEV_FEATURES = OUT_FEATURES x the compressed height;
      the 3D backbone's channels chain (ResVC's blocks need equal, even widths); list lengths that must
      agree do (BEV backbone levels, anchors vs CLASS_NAMES, per-class thresholds, sampling splits, test
      views); each anchor's feature_map_stride is the head's real stride; the RoI head's PART input is
      the BEV backbone's output width; the point encoding's used features are among our point columns.

The loaded config is a `ConfigDict`: nested plain dicts (a stage's section is an ordinary dict with
upper-case keys) that also allow attribute access (`cfg.MODEL.BACKBONE_3D.NUM_FILTERS`). Numbers
where a float is expected are floats (YAML `0` becomes 0.0). `derived(cfg)` gives the quantities the
builders need: grid_size_xyz, the sparse shape, the compressed height, the point-feature columns.
"""

from __future__ import annotations

import abc
import copy
import difflib
import math
import os
from typing import Any, Dict, Mapping, Optional

import yaml

from ..checks import InputError
from ..conventions import POINT_FEATURE_FIELDS
from ..ops.voxelize import grid_size_xyz

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
CONFIG_NAMES = ("released", "paper", "tiny")
BACKBONE_3D_BEV_STRIDE = 8  # VCEConv8x: x_conv4 / conv_out at stride 8 in x and y


class ConfigError(InputError):
    """A bad config: the message names the file and the key path."""


class ConfigDict(dict):
    """A dict with attribute access to its keys (read only through attributes; dict access as usual)."""

    def __getattr__(self, key):
        try:
            return self[key]
        except KeyError:
            raise AttributeError(f"config has no key {key!r}") from None

    def __dir__(self):
        return list(self.keys()) + list(super().__dir__())


def _to_configdict(x):
    if isinstance(x, dict):
        return ConfigDict((k, _to_configdict(v)) for k, v in x.items())
    if isinstance(x, list):
        return [_to_configdict(v) for v in x]
    return x


def _to_plain(x):
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_to_plain(v) for v in x]
    return x


# ------------------------------------------------------------------------------------------------
# schema nodes: check(value, path, err) -> the normalised value


def _path(parent: str, key) -> str:
    if isinstance(key, int):
        return f"{parent}[{key}]"
    return f"{parent}.{key}" if parent else str(key)


def _kind(v) -> str:
    return type(v).__name__


class _Err:
    def __init__(self, source: str):
        self.source = source

    def __call__(self, path: str, msg: str):
        where = f"{self.source}: " if self.source else ""
        raise ConfigError(f"{where}{path or '<top level>'}: {msg}")


class Node(abc.ABC):
    """A schema node: `check(value, key_path, err)` returns the validated value or calls `err`."""

    @abc.abstractmethod
    def check(self, v, path, err):
        ...


class Bool(Node):
    def check(self, v, path, err):
        if not isinstance(v, bool):
            err(path, f"expected true / false, got {v!r} ({_kind(v)})")
        return v


class Int(Node):
    def __init__(self, low=None, high=None):
        self.low, self.high = low, high

    def check(self, v, path, err):
        if isinstance(v, bool) or not isinstance(v, int):
            err(path, f"expected an integer, got {v!r} ({_kind(v)})")
        if self.low is not None and v < self.low:
            err(path, f"expected an integer >= {self.low}, got {v}")
        if self.high is not None and v > self.high:
            err(path, f"expected an integer <= {self.high}, got {v}")
        return v


class Float(Node):
    def __init__(self, low=None, high=None, low_open=False):
        self.low, self.high, self.low_open = low, high, low_open

    def check(self, v, path, err):
        if isinstance(v, str):
            try:
                float(v)
                hint = " (PyYAML reads an exponent number without a dot, e.g. 1e-7, as a string: write 1.0e-7)"
            except ValueError:
                hint = ""
            err(path, f"expected a number, got the string {v!r}{hint}")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            err(path, f"expected a number, got {v!r} ({_kind(v)})")
        v = float(v)
        if not math.isfinite(v):
            err(path, f"expected a finite number, got {v}")
        if self.low is not None and (v < self.low or (self.low_open and v == self.low)):
            err(path, f"expected a number {'>' if self.low_open else '>='} {self.low}, got {v}")
        if self.high is not None and v > self.high:
            err(path, f"expected a number <= {self.high}, got {v}")
        return v


class Str(Node):
    def __init__(self, choices=None):
        self.choices = tuple(choices) if choices is not None else None

    def check(self, v, path, err):
        if not isinstance(v, str):
            err(path, f"expected a string, got {v!r} ({_kind(v)})")
        if self.choices is not None and v not in self.choices:
            close = difflib.get_close_matches(v, self.choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            err(path, f"expected one of {list(self.choices)}, got {v!r}{hint}")
        return v


class Seq(Node):
    def __init__(self, item: Node, length: Optional[int] = None, min_len: int = 0):
        self.item, self.length, self.min_len = item, length, min_len

    def check(self, v, path, err):
        if not isinstance(v, list):
            err(path, f"expected a list, got {v!r} ({_kind(v)})")
        if self.length is not None and len(v) != self.length:
            err(path, f"expected a list of {self.length} entries, got {len(v)}")
        if len(v) < self.min_len:
            err(path, f"expected a list of at least {self.min_len} entries, got {len(v)}")
        return [self.item.check(x, _path(path, i), err) for i, x in enumerate(v)]


class Struct(Node):
    """A mapping with known keys: `required` must be there, `optional` may be."""

    def __init__(self, required: Mapping[str, Node], optional: Optional[Mapping[str, Node]] = None):
        self.required = dict(required)
        self.optional = dict(optional or {})

    def check(self, v, path, err):
        if not isinstance(v, dict):
            err(path, f"expected a mapping, got {v!r} ({_kind(v)})")
        known = {**self.required, **self.optional}
        for k in v:
            if k not in known:
                close = difflib.get_close_matches(str(k), list(known), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else f" (known keys: {sorted(known)})"
                err(_path(path, k), f"unknown key{hint}")
        for k in self.required:
            if k not in v:
                err(_path(path, k), "missing required key")
        return {k: known[k].check(x, _path(path, k), err) for k, x in v.items()}


class Tagged(Node):
    """A list of mappings told apart by their NAME (OpenPCDet's DATA_PROCESSOR, AUG_CONFIG_LIST)."""

    def __init__(self, variants: Mapping[str, Struct]):
        self.variants = dict(variants)

    def check(self, v, path, err):
        if not isinstance(v, list):
            err(path, f"expected a list, got {v!r} ({_kind(v)})")
        out = []
        for i, x in enumerate(v):
            p = _path(path, i)
            if not isinstance(x, dict) or "NAME" not in x:
                err(p, "expected a mapping with a NAME")
            name = Str(self.variants).check(x["NAME"], _path(p, "NAME"), err)
            s = self.variants[name]
            out.append(Struct({"NAME": Str(), **s.required}, s.optional).check(x, p, err))
        return out


def _mode(node: Node) -> Struct:
    return Struct({"train": node, "test": node})


_PROB = Float(0.0, 1.0)
_POS = Float(0.0, low_open=True)
_NONNEG = Float(0.0)
_VEC3 = Seq(Float(), length=3)
_POS3 = Seq(_POS, length=3)

_PREPARE = Struct({"filter_by_min_points": Seq(Str()), "filter_by_difficulty": Seq(Int())})
_DB_SAMPLING = {"USE_ROAD_PLANE": Bool(), "PREPARE": _PREPARE, "SAMPLE_GROUPS": Seq(Str()),
                "NUM_POINT_FEATURES": Int(1), "NUM_POINT_FEATURES_PSEUDO": Int(1),
                "DATABASE_WITH_FAKELIDAR": Bool(), "REMOVE_EXTRA_WIDTH": _VEC3, "LIMIT_WHOLE_SCENE": Bool()}
_AUGMENTOR = Tagged({
    "gt_sampling": Struct(_DB_SAMPLING),
    "da_sampling": Struct({**_DB_SAMPLING, "MIN_SAMPLING_DIS": _NONNEG, "MAX_SAMPLING_DIS": _NONNEG,
                           "OCCLUSION_NOISE": _NONNEG, "OCCLUSION_OFFSET": _NONNEG,
                           "SAMPLING_METHOD": Str(["LiDAR-aware"]), "VERT_RES": _POS, "HOR_RES": _POS}),
    "random_local_noise": Struct({"LOCAL_ROT_RANGE": Seq(Float(), 2), "TRANSLATION_STD": Seq(_NONNEG, 3),
                                  "GLOBAL_ROT_RANGE": Seq(Float(), 2), "EXTRA_WIDTH": _VEC3}),
    "random_world_rotation": Struct({"WORLD_ROT_ANGLE": Seq(Float(), 2)}),
    "random_world_flip": Struct({"ALONG_AXIS_LIST": Seq(Str(["x", "y"]))}),
    "random_world_scaling": Struct({"WORLD_SCALE_RANGE": Seq(_POS, 2)}),
    "random_local_trans": Struct({"TRANSLATION_STD": Seq(_NONNEG, 3)}),
    "random_local_pyramid_aug": Struct({"DROP_PROB": _PROB, "SPARSIFY_PROB": _PROB, "SPARSIFY_MAX_NUM": Int(0),
                                        "SWAP_PROB": _PROB, "SWAP_MAX_NUM": Int(0)}),
})
_X_TRANS = Tagged({
    "world_rotation": Struct({"WORLD_ROT_ANGLE": Seq(Float(), min_len=1)}),
    "world_flip": Struct({"ALONG_AXIS_LIST": Seq(Float(0.0, 1.0), min_len=1)}),
    "world_scaling": Struct({"WORLD_SCALE_RANGE": Seq(_POS, min_len=1)}),
})
_PROCESSOR = Tagged({
    "mask_points_and_boxes_outside_range": Struct({"REMOVE_OUTSIDE_BOXES": Bool()}),
    "shuffle_points": Struct({"SHUFFLE_ENABLED": _mode(Bool())}),
    "transform_points_to_voxels": Struct({"VOXEL_SIZE": _POS3, "MAX_POINTS_PER_VOXEL": Int(1),
                                          "MAX_NUMBER_OF_VOXELS": _mode(Int(1))}),
})
_DATA_CONFIG = Struct({
    "DATASET": Str(["KittiDatasetCMF", "KittiDatasetMM", "KittiDataset"]),
    "POINT_CLOUD_RANGE": Seq(Float(), length=6),
    "FOV_POINTS_ONLY": Bool(),
    "INPUT_DISCARD_RATE": Float(0.0, 1.0),
    "ROT_NUM": Int(1),
    "USE_VAN": Bool(),
    "DATA_SPLIT": _mode(Str()),
    "DATA_AUGMENTOR": Struct({"DISABLE_AUG_LIST": Seq(Str()), "AUG_CONFIG_LIST": _AUGMENTOR}),
    "X_TRANS": Struct({"AUG_CONFIG_LIST": _X_TRANS}),
    "POINT_FEATURE_ENCODING": Struct({"encoding_type": Str(["absolute_coordinates_encoding"]),
                                      "used_feature_list": Seq(Str(POINT_FEATURE_FIELDS), min_len=3),
                                      "src_feature_list": Seq(Str(POINT_FEATURE_FIELDS), min_len=3)}),
    "DATA_PROCESSOR": _PROCESSOR,
})

_ANCHOR = Struct({"class_name": Str(), "anchor_sizes": Seq(_POS3, min_len=1),
                  "anchor_rotations": Seq(Float(), min_len=1), "anchor_bottom_heights": Seq(Float(), min_len=1),
                  "align_center": Bool(), "feature_map_stride": Int(1), "matched_threshold": _PROB,
                  "unmatched_threshold": _PROB})
_NMS = {"NMS_TYPE": Str(["nms_gpu"]), "MULTI_CLASSES_NMS": Bool(), "NMS_PRE_MAXSIZE": Int(1),
        "NMS_POST_MAXSIZE": Int(1), "NMS_THRESH": _PROB}
_POOL_LAYER = Struct({"MLPS": Seq(Seq(Int(1), min_len=1), min_len=1), "QUERY_RANGES": Seq(Seq(Int(0), 3)),
                      "POOL_RADIUS": Seq(_POS), "NSAMPLE": Seq(Int(1)), "POOL_METHOD": Str(["max_pool"])})
_GRID_POOL = Struct({"ENABLE": Bool(), "FEATURES_SOURCE": Seq(Str(["x_conv1", "x_conv2", "x_conv3", "x_conv4"]),
                                                               min_len=1),
                     "PRE_MLP": Bool(), "GRID_SIZE": Int(1), "POOL_LAYERS": None})  # POOL_LAYERS: see below
_POINT_POOL = Struct({"ENABLE": Bool(), "USE_ROI_AWARE_POOL": Bool(), "POOL_SIZE": Int(1), "NUM_FEATURES": Int(1),
                      "MAX_POINTS_PER_VOXEL": Int(1), "NUM_POINTS": Int(1), "OUTPUT_DIM": Int(1),
                      "CHANNEL_MID": Seq(Int(1), min_len=1), "NUM_FEATURES_RAW": Int(1),
                      "POOL_METHOD": Str(["max", "avg"]),
                      "KERNEL_TYPE": Str(["coords_3x3", "coords_5x5_dilate", "coords_5x5", "coords_7x7"])})
_TARGET_STAGE = {"ROI_PER_IMAGE": Int(1), "FG_RATIO": _PROB, "SAMPLE_ROI_BY_EACH_CLASS": Bool(),
                 "CLS_SCORE_TYPE": Str(["roi_iou_x", "roi_iou", "cls"]), "CLS_FG_THRESH": Seq(_PROB, min_len=1),
                 "CLS_BG_THRESH": Seq(_PROB, min_len=1), "CLS_BG_THRESH_LO": _PROB, "HARD_BG_RATIO": _PROB,
                 "REG_FG_THRESH": Seq(_PROB, min_len=1)}
_SAMPLING_STAGE = {**_TARGET_STAGE, "SAM_PER_IMAGE": Int(1), "RANDOM_NUM": Int(1), "SAMPLING_EACH_BBOX": Int(1),
                   "OFFSET_THRESHOLD": Seq(_NONNEG, min_len=1), "SCALE_THRESHOLD": Seq(Float(0.0, 1.0, low_open=True),
                                                                                       min_len=1),
                   "IOU_THRESHOLD": Seq(Seq(_PROB, 2), min_len=1), "ENABLE_HARD_SAMPLING": Bool(),
                   "HARD_SAMPLING_THRESH": Seq(_PROB), "HARD_SAMPLING_RATIO": Seq(_PROB)}
_SAMPLING_STAGE.pop("ROI_PER_IMAGE")


class _StageMap(Node):
    """TARGET_CONFIG / SAMPLING_CONFIG: BOX_CODER plus STAGE0..STAGE{n-1} (n checked against ROT_NUM later)."""

    def __init__(self, stage: Struct):
        self.stage = stage

    def check(self, v, path, err):
        if not isinstance(v, dict):
            err(path, f"expected a mapping, got {v!r} ({_kind(v)})")
        out = {}
        for k, x in v.items():
            p = _path(path, k)
            if k == "BOX_CODER":
                out[k] = Str(["ResidualCoder"]).check(x, p, err)
            elif isinstance(k, str) and k.startswith("STAGE") and k[5:].isdigit():
                out[k] = self.stage.check(x, p, err)
            else:
                err(p, "unknown key (expected BOX_CODER or STAGE<i>)")
        if "BOX_CODER" not in v:
            err(_path(path, "BOX_CODER"), "missing required key")
        return out


class _PoolLayers(Node):
    def check(self, v, path, err):
        if not isinstance(v, dict):
            err(path, f"expected a mapping, got {v!r} ({_kind(v)})")
        return {k: _POOL_LAYER.check(x, _path(path, k), err) for k, x in v.items()}


_GRID_POOL.required["POOL_LAYERS"] = _PoolLayers()

_ROI_HEAD = Struct({
    "NAME": Str(["CPVIOUHead"]), "CLASS_AGNOSTIC": Bool(), "ROT_NUM": Int(1), "IOU_GENERATE": Bool(),
    "CROSS_ATTN": Bool(),
    "PART": Struct({"IN_CHANNEL": Int(1), "SIZE": Int(1), "GRID_OFFSETS": Seq(Float(), 2), "FEATMAP_STRIDE": _POS}),
    "SHARED_FC": Seq(Int(1), min_len=1), "CLS_FC": Seq(Int(1), min_len=1), "IOU_FC": Seq(Int(1), min_len=1),
    "REG_FC": Seq(Int(1), min_len=1), "DP_RATIO": Float(0.0, 1.0),
    "NMS_CONFIG": Struct({"TRAIN": Struct(_NMS),
                          "TEST": Struct(_NMS, {"USE_FAST_NMS": Bool(), "SCORE_THRESH": Float()})}),
    "ROI_GRID_POOL": _GRID_POOL, "ROI_GRID_POOL_MM": _GRID_POOL,
    "ROI_POINT_CROP": Struct({"POOL_EXTRA_WIDTH": Seq(_NONNEG, 3), "DEPTH_NORMALIZER": _POS}),
    "ROI_POINT_POOL": _POINT_POOL, "ROI_POINT_POOL_MM": _POINT_POOL,
    "TARGET_CONFIG": _StageMap(Struct(_TARGET_STAGE)),
    "SAMPLING_CONFIG": _StageMap(Struct(_SAMPLING_STAGE)),
    "LOSS_CONFIG": Struct({
        "CLS_LOSS": Str(["BinaryCrossEntropy"]), "REG_LOSS": Str(["smooth-l1"]), "IOU_LOSS": Str(["smooth-l1"]),
        "IOU_VALID_THRESHOLD": _PROB, "CORNER_LOSS_REGULARIZATION": Bool(), "GRID_3D_IOU_LOSS": Bool(),
        "LOSS_WEIGHTS": Struct({"rcnn_cls_weight": _NONNEG, "rcnn_reg_weight": _NONNEG, "rcnn_corner_weight": _NONNEG,
                                "rcnn_iou3d_weight": _NONNEG, "rcnn_iou_weight": _NONNEG,
                                "code_weights": Seq(_NONNEG, 7), "rcnn_voxel_aux_weight": _NONNEG,
                                "rcnn_point_aux_weight": _NONNEG})},
        # ours: the IoU branch's target metric (the paper's IoU / GIoU / DIoU / CIoU table); default iou
        {"IOU_TARGET": Str(["iou", "giou", "diou", "ciou"])}),
})

_MODEL = Struct({
    "NAME": Str(["VoxelRCNN"]),
    "VFE": Struct({"NAME": Str(["MeanVFE"]), "MODEL": Str(["max", "mean"])}),
    "BACKBONE_3D": Struct({
        "NAME": Str(["VCEConv8x"]), "NUM_FILTERS": Seq(Int(1), length=4), "OUT_FEATURES": Int(1),
        "DOWNSAMPLE_KERNEL_SIZE": Seq(Int(1)), "DOWNSAMPLE_STRIDE": Seq(Int(1)),
        "RETURN_NUM_FEATURES_AS_DICT": Bool(), "SD_BRANCH": Bool(), "DOWN_KERNEL_SIZE": Seq(Int(1), min_len=1),
        "DOWN_STRIDE": Seq(Int(1), min_len=1), "DOWN_FILTERS": Seq(Int(0), min_len=1), "DOWN_LAST_LAYERS": Int(0),
        "RESVC_BRANCH": Bool(), "MM": Bool(), "LAYER_DISCARD_RATE": Float(0.0, 1.0), "LAYER_DISCARD": Bool()},
        {"RESVC_DUPLICATE_PIXELS": Str(["mean", "spconv_cpu"]), "last_pad": Int(0)}),
    "MAP_TO_BEV": Struct({"NAME": Str(["HeightCompression"]), "NUM_BEV_FEATURES": Int(1)}),
    "BACKBONE_2D": Struct({"NAME": Str(["BaseBEVBackbone"]), "LAYER_NUMS": Seq(Int(0), min_len=1),
                           "LAYER_STRIDES": Seq(Int(1), min_len=1), "NUM_FILTERS": Seq(Int(1), min_len=1),
                           "UPSAMPLE_STRIDES": Seq(Int(1), min_len=1), "NUM_UPSAMPLE_FILTERS": Seq(Int(1), min_len=1)}),
    "DENSE_HEAD": Struct({
        "NAME": Str(["AnchorHeadSingle"]), "CLASS_AGNOSTIC": Bool(), "USE_DIRECTION_CLASSIFIER": Bool(),
        "DIR_OFFSET": Float(), "DIR_LIMIT_OFFSET": Float(0.0, 1.0), "NUM_DIR_BINS": Int(1),
        "ANCHOR_GENERATOR_CONFIG": Seq(_ANCHOR, min_len=1),
        "TARGET_ASSIGNER_CONFIG": Struct({"NAME": Str(["AxisAlignedTargetAssigner"]), "POS_FRACTION": Float(-1.0, 1.0),
                                          "SAMPLE_SIZE": Int(1), "NORM_BY_NUM_EXAMPLES": Bool(), "MATCH_HEIGHT": Bool(),
                                          "BOX_CODER": Str(["ResidualCoder"])}),
        "LOSS_CONFIG": Struct({"LOSS_WEIGHTS": Struct({"cls_weight": _NONNEG, "loc_weight": _NONNEG,
                                                       "dir_weight": _NONNEG, "code_weights": Seq(_NONNEG, 7)})}),
    }, {"ANCHOR_MASK": Bool(), "ANCHOR_MASK_UPSTREAM": Bool()}),
    "ROI_HEAD": _ROI_HEAD,
    "POST_PROCESSING": Struct({
        "RECALL_THRESH_LIST": Seq(_PROB), "SCORE_THRESH": Float(), "IOU_THRESH": _PROB, "OUTPUT_RAW_SCORE": Bool(),
        "EVAL_METRIC": Str(["kitti"]), "USE_IOU_TO_RECTIFY_SCORE": Bool(), "IOU_RECTIFIER": Seq(_PROB),
        "NMS_CONFIG": Struct(_NMS, {"ADAPTIVE": Bool()})}),  # ADAPTIVE: ours (models.post_processing)
})

_OPTIMIZATION = Struct({
    "BATCH_SIZE_PER_GPU": Int(1), "NUM_EPOCHS": Int(1), "OPTIMIZER": Str(["adam_onecycle", "adam", "sgd"]),
    "LR": _POS, "WEIGHT_DECAY": _NONNEG, "MOMENTUM": _NONNEG, "MOMS": Seq(_NONNEG, 2), "PCT_START": _PROB,
    "DIV_FACTOR": _POS, "DECAY_STEP_LIST": Seq(Int(0)), "LR_DECAY": _NONNEG, "LR_CLIP": _NONNEG,
    "LR_WARMUP": Bool(), "WARMUP_EPOCH": Int(0), "GRAD_NORM_CLIP": _NONNEG,
})

SCHEMA = Struct({"CLASS_NAMES": Seq(Str(), min_len=1), "DATA_CONFIG": _DATA_CONFIG, "MODEL": _MODEL,
                 "OPTIMIZATION": _OPTIMIZATION})


# ------------------------------------------------------------------------------------------------
# YAML reading (duplicate keys refused) and _BASE_CONFIG_ merging


class _StrictLoader(yaml.SafeLoader):
    pass


def _construct_mapping(loader, node, deep=False):
    keys = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in keys:
            raise ConfigError(f"{loader.name}: line {key_node.start_mark.line + 1}: duplicate key {key!r}")
        keys.add(key)
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _read_yaml(path: str):
    try:
        with open(path, "r", encoding="utf-8") as f:
            loader = _StrictLoader(f)
            loader.name = os.path.basename(path)
            try:
                return loader.get_single_data()
            finally:
                loader.dispose()
    except yaml.YAMLError as e:
        raise ConfigError(f"{os.path.basename(path)}: not valid YAML: {e}") from None


def _merge(base: dict, new: dict) -> dict:
    out = dict(base)
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _load_file(path: str, seen=()) -> dict:
    name = os.path.basename(path)
    if path in seen:
        raise ConfigError(f"{name}: _BASE_CONFIG_ cycle through {[os.path.basename(p) for p in seen]}")
    data = _read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: expected a mapping at the top level, got {_kind(data)}")
    base = data.pop("_BASE_CONFIG_", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{name}: _BASE_CONFIG_: expected a file name, got {base!r}")
    base_path = base if os.path.isabs(base) else os.path.join(os.path.dirname(path), base)
    if not os.path.isfile(base_path):
        raise ConfigError(f"{name}: _BASE_CONFIG_: no such file {base_path!r}")
    return _merge(_load_file(os.path.abspath(base_path), tuple(seen) + (path,)), data)


def config_path(name: str) -> str:
    """The packaged file of config `name` (one of CONFIG_NAMES)."""
    if name not in CONFIG_NAMES:
        raise ConfigError(f"config: unknown name {name!r}; known: {list(CONFIG_NAMES)} (or give a .yaml path)")
    return os.path.join(CONFIG_DIR, name + ".yaml")


def load_config(name_or_path) -> ConfigDict:
    """Load and validate a config: a packaged name ('released', 'paper', 'tiny') or a YAML file path.

    Raises ConfigError naming the file and the key path of the first problem found.
    """
    if isinstance(name_or_path, (str, os.PathLike)):
        s = os.fspath(name_or_path)
        if s in CONFIG_NAMES:
            path = config_path(s)
        elif os.path.isfile(s):
            path = os.path.abspath(s)
        else:
            raise ConfigError(f"config: {s!r} is neither a known config {list(CONFIG_NAMES)} nor a file")
    else:
        raise ConfigError(f"config: expected a config name or a path, got {type(name_or_path).__name__}")
    return validate_config(_load_file(path), source=os.path.basename(path))


def validate_config(cfg: Mapping, source: str = "<config>") -> ConfigDict:
    """Validate a config given as nested dicts (as read from YAML); returns a normalised ConfigDict."""
    err = _Err(source)
    out = SCHEMA.check(_to_plain(cfg), "", err)
    _check_consistency(out, err)
    out = _to_configdict(out)
    object.__setattr__(out, "source", source)
    return out


# ------------------------------------------------------------------------------------------------
# consistency


def _voxel_processor(cfg):
    for i, p in enumerate(cfg["DATA_CONFIG"]["DATA_PROCESSOR"]):
        if p["NAME"] == "transform_points_to_voxels":
            return i, p
    return None, None


def _conv_out(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


def compressed_height(grid_z: int) -> int:
    """The z size of VCEConv8x's conv_out for a voxel grid of grid_z (sparse z = grid_z + 1, §2.1):
    conv2 / conv3 k3 s2 p1, conv4 k3 s2 p0 (z), conv_out k3 s2 p0 (z)."""
    z = grid_z + 1
    for k, s, p in ((3, 2, 1), (3, 2, 1), (3, 2, 0), (3, 2, 0)):
        z = _conv_out(z, k, s, p)
    return z


def _grid(cfg, err):
    dc = cfg["DATA_CONFIG"]
    r = dc["POINT_CLOUD_RANGE"]
    for d in range(3):
        if not r[d + 3] > r[d]:
            err(f"DATA_CONFIG.POINT_CLOUD_RANGE[{d + 3}]", f"expected max > min on axis {'xyz'[d]}, got {r}")
    i, vox = _voxel_processor(cfg)
    if vox is None:
        err("DATA_CONFIG.DATA_PROCESSOR", "needs a transform_points_to_voxels entry")
    path = f"DATA_CONFIG.DATA_PROCESSOR[{i}].VOXEL_SIZE"
    grid = []
    for d in range(3):
        q = (r[d + 3] - r[d]) / vox["VOXEL_SIZE"][d]
        if abs(q - round(q)) > 1e-6 * max(1.0, q):
            err(f"{path}[{d}]", f"the range extent {r[d + 3] - r[d]:g} m on axis {'xyz'[d]} is not a whole number "
                                f"of {vox['VOXEL_SIZE'][d]:g} m voxels ({q:.6g})")
        grid.append(int(round(q)))
    # the voxelizer computes the grid in float32 (ops.voxelize.voxel_params); it must agree
    g32 = [int(g) for g in grid_size_xyz(r, vox["VOXEL_SIZE"])]
    if g32 != grid:
        err(path, f"the float32 grid {g32} of the voxelizer differs from the float64 one {grid}")
    return grid, path


def _check_consistency(cfg, err):
    names = cfg["CLASS_NAMES"]
    for i, n in enumerate(names):
        if names.index(n) != i:
            err(f"CLASS_NAMES[{i}]", f"duplicate class name {n!r}")
    dc, m = cfg["DATA_CONFIG"], cfg["MODEL"]

    # point encoding: our columns, x y z first
    enc = dc["POINT_FEATURE_ENCODING"]
    if tuple(enc["src_feature_list"]) != POINT_FEATURE_FIELDS:
        err("DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list",
            f"must list our point columns {list(POINT_FEATURE_FIELDS)}, got {enc['src_feature_list']}")
    used = enc["used_feature_list"]
    if used[:3] != ["x", "y", "z"]:
        err("DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list", f"must start with x, y, z, got {used}")
    for i, f in enumerate(used):
        if used.index(f) != i:
            err(f"DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list[{i}]", f"duplicate feature {f!r}")

    # voxel grid and the 3D backbone's strides
    grid, vpath = _grid(cfg, err)
    s3 = BACKBONE_3D_BEV_STRIDE
    for d in range(2):
        if grid[d] % s3:
            err(f"{vpath}[{d}]", f"grid size {grid[d]} on axis {'xy'[d]} is not divisible by the 3D backbone's "
                                 f"BEV stride {s3}")
    depth = compressed_height(grid[2])
    if depth < 1:
        err(f"{vpath}[2]", f"grid z size {grid[2]} is too small for VCEConv8x's z downsampling "
                           f"(needs at least 24 voxels in z)")

    b3 = m["BACKBONE_3D"]
    nf = b3["NUM_FILTERS"]
    if b3["MM"]:
        # ResConvBlock(c1, c2) feeds the down-sampled input (c2 channels) to convs built for c1 (§2.3)
        for i in range(1, 4):
            if nf[i] != nf[0]:
                err(f"MODEL.BACKBONE_3D.NUM_FILTERS[{i}]", f"the pseudo path's ResConvBlocks need equal widths: "
                                                           f"{nf[i]} does not chain with {nf[0]} ({nf})")
    n_levels = len(b3["DOWN_STRIDE"])
    for key in ("DOWN_KERNEL_SIZE", "DOWN_FILTERS"):
        if len(b3[key]) != n_levels:
            err(f"MODEL.BACKBONE_3D.{key}", f"expected {n_levels} entries (one per DOWN_STRIDE level), "
                                            f"got {len(b3[key])}")
    for i, k in enumerate(b3["DOWN_KERNEL_SIZE"]):
        if k % 2 == 0:
            err(f"MODEL.BACKBONE_3D.DOWN_KERNEL_SIZE[{i}]", f"expected an odd kernel size, got {k}")
    n_bev = b3["OUT_FEATURES"] * depth
    if m["MAP_TO_BEV"]["NUM_BEV_FEATURES"] != n_bev:
        err("MODEL.MAP_TO_BEV.NUM_BEV_FEATURES",
            f"HeightCompression gives OUT_FEATURES {b3['OUT_FEATURES']} x height {depth} = {n_bev}, "
            f"got {m['MAP_TO_BEV']['NUM_BEV_FEATURES']}")

    # BEV backbone: level lists agree, the strides bring every level to one map size
    b2 = m["BACKBONE_2D"]
    n = len(b2["LAYER_NUMS"])
    for key in ("LAYER_STRIDES", "NUM_FILTERS"):
        if len(b2[key]) != n:
            err(f"MODEL.BACKBONE_2D.{key}", f"expected {n} entries (one per LAYER_NUMS level), got {len(b2[key])}")
    for key in ("UPSAMPLE_STRIDES", "NUM_UPSAMPLE_FILTERS"):
        if len(b2[key]) != n:
            err(f"MODEL.BACKBONE_2D.{key}", f"expected {n} entries (one per level), got {len(b2[key])}")
    hw = (grid[0] // s3, grid[1] // s3)
    s0, up0 = b2["LAYER_STRIDES"][0], b2["UPSAMPLE_STRIDES"][0]
    if (s3 * s0) % up0:
        err("MODEL.BACKBONE_2D.UPSAMPLE_STRIDES[0]", f"the output stride {s3} x {s0} / {up0} is not a whole number")
    cum = 1
    for i, s in enumerate(b2["LAYER_STRIDES"]):
        cum *= s
        if hw[0] % cum or hw[1] % cum:
            err(f"MODEL.BACKBONE_2D.LAYER_STRIDES[{i}]", f"the BEV map {hw[1]} x {hw[0]} (y x x) is not divisible by "
                                                         f"the cumulative stride {cum}")
        # every level's deblock output must land on level 0's output grid: cum_i / up_i = s0 / up0
        if cum * up0 != s0 * b2["UPSAMPLE_STRIDES"][i]:
            err(f"MODEL.BACKBONE_2D.UPSAMPLE_STRIDES[{i}]",
                f"level {i} is at stride {cum}, so its deblock must upsample by {cum * up0 / s0:g} to meet level 0 "
                f"(stride {s0} / {up0}), got {b2['UPSAMPLE_STRIDES'][i]}")
    head_stride = s3 * s0 // up0
    c2d = sum(b2["NUM_UPSAMPLE_FILTERS"])

    # anchors: one per class, in CLASS_NAMES order, at the head's stride
    dh = m["DENSE_HEAD"]
    anchors = dh["ANCHOR_GENERATOR_CONFIG"]
    if len(anchors) != len(names):
        err("MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG", f"expected one entry per class of CLASS_NAMES "
                                                        f"({len(names)}), got {len(anchors)}")
    for i, a in enumerate(anchors):
        p = f"MODEL.DENSE_HEAD.ANCHOR_GENERATOR_CONFIG[{i}]"
        if a["class_name"] != names[i]:
            err(f"{p}.class_name", f"expected {names[i]!r} (CLASS_NAMES[{i}]), got {a['class_name']!r}")
        if a["feature_map_stride"] != head_stride:
            err(f"{p}.feature_map_stride", f"the dense head sees the BEV map at stride {head_stride}, "
                                           f"got {a['feature_map_stride']}")
        if a["unmatched_threshold"] > a["matched_threshold"]:
            err(f"{p}.unmatched_threshold", f"{a['unmatched_threshold']} > matched_threshold {a['matched_threshold']}")
        if len(a["anchor_bottom_heights"]) != 1:
            err(f"{p}.anchor_bottom_heights", "expected one bottom height (as upstream)")
    if not (0.0 <= dh["DIR_LIMIT_OFFSET"] <= 1.0):
        err("MODEL.DENSE_HEAD.DIR_LIMIT_OFFSET", "expected a value in [0, 1]")

    # RoI head section (models.roi_head)
    rh = m["ROI_HEAD"]
    if rh["PART"]["IN_CHANNEL"] != c2d:
        err("MODEL.ROI_HEAD.PART.IN_CHANNEL", f"the BEV backbone outputs sum(NUM_UPSAMPLE_FILTERS) = {c2d} "
                                              f"channels, got {rh['PART']['IN_CHANNEL']}")
    T = rh["ROT_NUM"]
    if dc["ROT_NUM"] != T:
        err("DATA_CONFIG.ROT_NUM", f"the test-time views must match MODEL.ROI_HEAD.ROT_NUM {T}, got {dc['ROT_NUM']}")
    for i, aug in enumerate(dc["X_TRANS"]["AUG_CONFIG_LIST"]):
        for k, v in aug.items():
            if k != "NAME" and len(v) < T:
                err(f"DATA_CONFIG.X_TRANS.AUG_CONFIG_LIST[{i}].{k}", f"expected {T} views (ROT_NUM), got {len(v)}")
    for sect, needed in (("TARGET_CONFIG", True), ("SAMPLING_CONFIG", rh["IOU_GENERATE"])):
        stages = rh[sect]
        for t in range(T):
            if needed and f"STAGE{t}" not in stages:
                err(f"MODEL.ROI_HEAD.{sect}.STAGE{t}", f"missing: ROT_NUM = {T} iterations")
        for k, st in stages.items():
            if k == "BOX_CODER":
                continue
            p = f"MODEL.ROI_HEAD.{sect}.{k}"
            if sect == "TARGET_CONFIG":
                for key in ("CLS_FG_THRESH", "CLS_BG_THRESH", "REG_FG_THRESH"):
                    if len(st[key]) != len(names):
                        err(f"{p}.{key}", f"expected one threshold per class ({len(names)}), got {len(st[key])}")
            else:
                n_split = len(st["IOU_THRESHOLD"])
                for key in ("OFFSET_THRESHOLD", "SCALE_THRESHOLD"):
                    if len(st[key]) != n_split:
                        err(f"{p}.{key}", f"expected one value per IOU_THRESHOLD split ({n_split}), got {len(st[key])}")
                for j, (lo, hi) in enumerate(st["IOU_THRESHOLD"]):
                    if not lo < hi:
                        err(f"{p}.IOU_THRESHOLD[{j}]", f"expected lo < hi, got [{lo}, {hi}]")
                roi_per_image = rh["TARGET_CONFIG"].get(k, {}).get("ROI_PER_IMAGE")
                if roi_per_image is not None and st["SAM_PER_IMAGE"] > roi_per_image:
                    err(f"{p}.SAM_PER_IMAGE", f"{st['SAM_PER_IMAGE']} generated proposals exceed the "
                                              f"{roi_per_image} RoIs per image of TARGET_CONFIG.{k}")
    for pool in ("ROI_GRID_POOL", "ROI_GRID_POOL_MM"):
        gp = rh[pool]
        p = f"MODEL.ROI_HEAD.{pool}"
        if sorted(gp["POOL_LAYERS"]) != sorted(gp["FEATURES_SOURCE"]):
            err(f"{p}.POOL_LAYERS", f"expected one entry per FEATURES_SOURCE {gp['FEATURES_SOURCE']}, "
                                    f"got {sorted(gp['POOL_LAYERS'])}")
        for src, layer in gp["POOL_LAYERS"].items():
            n_scale = len(layer["MLPS"])
            for key in ("QUERY_RANGES", "POOL_RADIUS", "NSAMPLE"):
                if len(layer[key]) != n_scale:
                    err(f"{p}.POOL_LAYERS.{src}.{key}", f"expected one entry per MLPS scale ({n_scale}), "
                                                        f"got {len(layer[key])}")
    nc = len(names)
    pp = m["POST_PROCESSING"]
    if pp["USE_IOU_TO_RECTIFY_SCORE"] and len(pp["IOU_RECTIFIER"]) != nc:
        err("MODEL.POST_PROCESSING.IOU_RECTIFIER",
            f"expected one beta per class ({nc}), got {len(pp['IOU_RECTIFIER'])}")
    if len(pp["IOU_RECTIFIER"]) not in (1, nc):
        err("MODEL.POST_PROCESSING.IOU_RECTIFIER", f"expected 1 or {nc} values, got {len(pp['IOU_RECTIFIER'])}")


# ------------------------------------------------------------------------------------------------
# derived quantities


def derived(cfg: Mapping) -> Dict[str, Any]:
    """What the builders need from a validated config (OpenPCDet's dataset-side model_info and more).

    Returns a dict: point_cloud_range (6 floats), voxel_size (3 floats), grid_size (x, y, z ints),
    sparse_shape (z + 1, y, x), compressed_height (conv_out's z size), max_points_per_voxel,
    max_number_of_voxels {"train", "test"}, point_feature_columns (indices into our point columns of the
    used features), num_rawpoint_features (their count), class_names.
    """
    dc = cfg["DATA_CONFIG"]
    _, vox = _voxel_processor(cfg)
    grid, _ = _grid(cfg, _Err(getattr(cfg, "source", "")))
    used = dc["POINT_FEATURE_ENCODING"]["used_feature_list"]
    return {
        "point_cloud_range": [float(v) for v in dc["POINT_CLOUD_RANGE"]],
        "voxel_size": [float(v) for v in vox["VOXEL_SIZE"]],
        "grid_size": tuple(grid),
        "sparse_shape": (grid[2] + 1, grid[1], grid[0]),
        "compressed_height": compressed_height(grid[2]),
        "max_points_per_voxel": int(vox["MAX_POINTS_PER_VOXEL"]),
        "max_number_of_voxels": dict(vox["MAX_NUMBER_OF_VOXELS"]),
        "point_feature_columns": [POINT_FEATURE_FIELDS.index(f) for f in used],
        "num_rawpoint_features": len(used),
        "class_names": list(cfg["CLASS_NAMES"]),
    }


__all__ = ["ConfigError", "ConfigDict", "CONFIG_NAMES", "load_config", "validate_config", "config_path", "derived",
           "compressed_height"]
