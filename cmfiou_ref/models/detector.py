"""The detector object, OpenPCDet's shape (ARCHITECTURE.md "The detector's stages"), and the frame-to-batch path.

`build_detector(cfg, seed=0, dtype=np.float32)` builds the stages of a validated config
(models.config.load_config) in upstream order, each from its config section, a scope of one `Params`
and OpenPCDet's model_info_dict, exactly as OpenPCDet's Detector3DTemplate.build_networks does:

    module_list[i]     name                cfg section              class (module)
    0                  vfe                 MODEL.VFE                MeanVFE (models.vfe)
    1                  backbone_3d         MODEL.BACKBONE_3D        VCEConv8x (models.backbone3d)
    2                  map_to_bev_module   MODEL.MAP_TO_BEV         HeightCompression (models.map_to_bev)
    3                  backbone_2d         MODEL.BACKBONE_2D        BaseBEVBackbone (models.backbone2d)
    4                  dense_head          MODEL.DENSE_HEAD         AnchorHeadSingle (models.anchor_head)
    5                  roi_head            MODEL.ROI_HEAD           CPVIOUHead (models.roi_head)

The RoI head's NMS_CONFIG drives the dense head's proposal layer (model_info["nms_config"], as upstream's
roi_head.proposal_layer reads it); `to_stage="dense_head"` builds the first stage only (proposals).
Final boxes: models.post_processing.post_processing(cfg, out) on the forward's output.

model_info (OpenPCDet's keys): num_rawpoint_features, num_point_features, grid_size (x, y, z),
point_cloud_range, voxel_size, class_names, num_class, plus point_feature_columns / num_src_point_features
(the point encoding, applied by the vfe), use_mm (BACKBONE_3D.MM), nms_config; each stage then updates
what the next reads: vfe / backbone_3d -> num_point_features (and backbone_channels), map_to_bev_module
and backbone_2d -> num_bev_features. Weights are drawn from one numpy Generator(seed) in module order.
The entry `global_step` (int64 (1,), a buffer, as upstream) comes first in the state_dict.

Running it (no autograd; every stage has its hand-written backward):

    out, caches = det.forward(batch, training=True)    # out: a NEW dict, batch + every stage's writes
    loss, terms, d_out = det.get_training_loss(out, caches)
    d_batch = det.backward(d_out, caches)              # parameter gradients accumulate in det.params.grads

`forward` hands each stage exactly the keys it reads (Stage.take_inputs, plus `reads_training` keys in
training) and merges the new dict it returns; `from_stage` / `to_stage` run a slice of module_list (a
porter runs `backbone_2d` on its own `spatial_features`). `backward` walks the stages that ran in
reverse, giving each the accumulated gradients of the keys it wrote and summing what it returns into
the gradients of the keys it read (arrays add; dicts of per-level gradients add name by name).
`get_training_loss` sums the losses of the stages with a `get_loss` (the dense head's RPN loss and the RoI
head's RCNN loss) and returns every term by name, plus "loss".

Frame-to-batch (`frame_sample`, `make_batch`, `synthetic_batch`): points in our layout (N, 9)
[x y z u v r g b tag] (data.pseudo_points) -> the config's range crop (x / y, data.calib.range_mask) and
voxelization (ops.voxelize, DATA_PROCESSOR's VOXEL_SIZE / MAX_POINTS_PER_VOXEL / MAX_NUMBER_OF_VOXELS)
of the raw and the pseudo points separately -> data.dataset.collate. `synthetic_batch` draws
data.synthetic frames (LiDAR scan, rendered image and its true depth as the completed depth), which
gives the batch points, points_mm, voxels(_mm), voxel_coords(_mm), voxel_num_points(_mm), calib,
gt_boxes and, in training, aug_param (identity: no augmentation is applied) and the pseudo discard.
"""

from __future__ import annotations

import inspect
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from ..checks import InputError, check_finite_tree, finite_scans_at_boundaries
from ..nn.params import Params
from . import config as _config
from .stage import Stage

STAGE_NAMES = ("vfe", "backbone_3d", "map_to_bev_module", "backbone_2d", "dense_head", "roi_head")
_SECTIONS = {"vfe": "VFE", "backbone_3d": "BACKBONE_3D", "map_to_bev_module": "MAP_TO_BEV",
             "backbone_2d": "BACKBONE_2D", "dense_head": "DENSE_HEAD", "roi_head": "ROI_HEAD"}


def _stage_class(name: str, cls_name: str):
    """The class `cls_name` of stage `name` (imported here so each module loads only when built)."""
    if name == "vfe":
        from . import vfe as mod
    elif name == "backbone_3d":
        from . import backbone3d as mod
    elif name == "map_to_bev_module":
        from . import map_to_bev as mod
    elif name == "backbone_2d":
        from . import backbone2d as mod
    elif name == "dense_head":
        from . import anchor_head as mod
    elif name == "roi_head":
        from . import roi_head as mod
    else:
        raise InputError(f"{name}: no such stage (expected one of {STAGE_NAMES})")
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise InputError(f"MODEL.{_SECTIONS[name]}.NAME: no class {cls_name!r} in {mod.__name__}")
    return cls


class StageRun(NamedTuple):
    """What one stage's forward left for backward / get_loss."""

    name: str
    outputs: Dict[str, Any]
    cache: Any


def _add_grad(a, b):
    """a + b for gradients: arrays add, dicts of arrays add name by name, None is zero."""
    if a is None:
        return b
    if b is None:
        return a
    if isinstance(a, Mapping) or isinstance(b, Mapping):
        if not (isinstance(a, Mapping) and isinstance(b, Mapping)):
            raise InputError("gradient: cannot add a dict of gradients and an array")
        out = dict(a)
        for k, v in b.items():
            out[k] = _add_grad(out.get(k), v)
        return out
    return a + b


class Detector:
    """The stages in module_list order, one Params for all of them (see the module docstring)."""

    def __init__(self, cfg: Mapping, params: Params, module_list: List[Stage], model_info: Dict[str, Any],
                 dtype):
        self.cfg = cfg
        self.params = params
        self.module_list = list(module_list)
        self.model_info = model_info
        self.dtype = np.dtype(dtype)
        for s in self.module_list:
            setattr(self, s.name, s)  # det.backbone_3d, as OpenPCDet's attribute per module
        self.roi_head = getattr(self, "roi_head", None)

    # ---- stages --------------------------------------------------------------------------------
    @property
    def stage_names(self) -> List[str]:
        return [s.name for s in self.module_list]

    def stage(self, name: str) -> Stage:
        for s in self.module_list:
            if s.name == name:
                return s
        raise InputError(f"stage: no stage named {name!r}; the detector has {self.stage_names}")

    def _slice(self, from_stage, to_stage):
        names = self.stage_names
        i = 0 if from_stage is None else names.index(self.stage(from_stage).name)
        j = len(names) if to_stage is None else names.index(self.stage(to_stage).name) + 1
        if i >= j:
            raise InputError(f"from_stage {from_stage!r} comes after to_stage {to_stage!r}")
        return self.module_list[i:j]

    @staticmethod
    def _inputs(stage: Stage, batch: Mapping, training: bool):
        inputs = stage.take_inputs(batch)
        if training:
            extra = getattr(stage, "reads_training", ())
            missing = [k for k in extra if k not in batch]
            if missing:
                raise InputError(f"{stage.name}: training needs the batch key(s) {missing}")
            inputs.update({k: batch[k] for k in extra})
        return inputs

    # ---- forward / loss / backward -------------------------------------------------------------
    def forward(self, batch: Mapping[str, Any], training: bool, *, rng: Optional[np.random.Generator] = None,
                from_stage: Optional[str] = None, to_stage: Optional[str] = None):
        """Run module_list (or the slice from_stage..to_stage) on `batch`.

        Returns (out, caches): out is a new dict holding batch's entries and every stage's outputs;
        caches is the list of StageRun for backward / get_training_loss. `rng` is handed to the stages
        whose forward takes one (backbone_3d's layer-wise voxel discard), so a run can be repeated exactly.
        """
        if not isinstance(batch, Mapping):
            raise InputError(f"batch: expected a dict, got {type(batch).__name__}")
        out = dict(batch)
        runs = []
        scanned = set()  # keys whose values are known finite: each batch key and each output scanned once
        for stage in self._slice(from_stage, to_stage):
            inputs = self._inputs(stage, out, training)
            kw = {}
            if rng is not None and "rng" in inspect.signature(stage.forward).parameters:
                kw["rng"] = rng
            # finite scans at the stage's boundaries instead of inside every op (checks.finite_scans_at_boundaries)
            for k, v in inputs.items():
                if k not in scanned:
                    check_finite_tree(f"{stage.name}: batch[{k!r}]", v)
                    scanned.add(k)
            with finite_scans_at_boundaries():
                outputs, cache = stage.forward(inputs, training, **kw)
            for k, v in outputs.items():
                check_finite_tree(f"{stage.name}: output {k!r}", v)
            scanned.update(outputs)
            out.update(outputs)
            runs.append(StageRun(stage.name, outputs, cache))
        return out, runs

    def get_training_loss(self, out: Mapping[str, Any], caches: Sequence[StageRun]):
        """(loss, terms, d_out): the sum of the heads' losses, every term by name (floats) plus "loss",
        and d loss / d the heads' outputs, keyed like the batch, ready for `backward`."""
        loss = 0.0
        terms: Dict[str, float] = {}
        d_out: Dict[str, Any] = {}
        n_heads = 0
        for run in caches:
            stage = self.stage(run.name)
            if not hasattr(stage, "get_loss"):
                continue
            n_heads += 1
            l, t, d = stage.get_loss(run.outputs, run.cache)
            loss = loss + float(l)
            for k, v in t.items():
                if k in terms:
                    raise InputError(f"{run.name}: loss term {k!r} is also another head's")
                terms[k] = float(v)
            for k, v in d.items():
                d_out[k] = _add_grad(d_out.get(k), v)
        if n_heads == 0:
            raise InputError("get_training_loss: no stage with a loss ran (run the forward through dense_head)")
        terms["loss"] = float(loss)
        return float(loss), terms, d_out

    def backward(self, d_out: Mapping[str, Any], caches: Sequence[StageRun]) -> Dict[str, Any]:
        """Walk the stages that ran in reverse; returns the gradients of the batch keys the first stage
        read (voxels, voxels_mm for the full model; whatever the slice's first stage reads otherwise).
        Parameter gradients accumulate (+=) in self.params.grads."""
        grads: Dict[str, Any] = {k: v for k, v in d_out.items() if v is not None}
        for run in reversed(list(caches)):
            stage = self.stage(run.name)
            d_outputs = {k: grads.pop(k) for k in stage.writes if k in grads}
            if not d_outputs:
                continue  # nothing downstream depends on this stage's outputs
            with finite_scans_at_boundaries():  # the optimiser rejects a non-finite parameter gradient by name
                d_inputs = stage.backward(d_outputs, run.cache)
            for k, g in d_inputs.items():
                if g is not None:
                    grads[k] = _add_grad(grads.get(k), g)
        return grads

    def forward_backward(self, batch: Mapping[str, Any], *, rng: Optional[np.random.Generator] = None):
        """One training step's gradients: forward (training), loss, backward. Returns (loss, terms, out)."""
        out, caches = self.forward(batch, True, rng=rng)
        loss, terms, d_out = self.get_training_loss(out, caches)
        self.backward(d_out, caches)
        return loss, terms, out

    # ---- parameters ----------------------------------------------------------------------------
    def state_dict(self):
        """Every parameter and buffer by upstream key (global_step first), copies."""
        return self.params.state_dict()

    def load_state_dict(self, sd: Mapping[str, np.ndarray], strict: bool = True, cast: bool = False) -> None:
        self.params.load_state_dict(sd, strict=strict, cast=cast)

    def zero_grad(self) -> None:
        self.params.zero_grad()

    def update_global_step(self) -> None:
        self.params["global_step"][0] += 1


def _model_info(cfg) -> Dict[str, Any]:
    d = _config.derived(cfg)
    m = cfg["MODEL"]
    return {
        "num_rawpoint_features": d["num_rawpoint_features"],
        "num_point_features": d["num_rawpoint_features"],
        "point_feature_columns": d["point_feature_columns"],
        "num_src_point_features": len(cfg["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["src_feature_list"]),
        "grid_size": d["grid_size"],
        "point_cloud_range": d["point_cloud_range"],
        "voxel_size": d["voxel_size"],
        "class_names": d["class_names"],
        "num_class": len(d["class_names"]),
        "use_mm": bool(m["BACKBONE_3D"].get("MM", True)),
        "nms_config": m["ROI_HEAD"]["NMS_CONFIG"] if "ROI_HEAD" in m else None,
    }


def build_detector(cfg, seed: int = 0, dtype=np.float32, *, to_stage: Optional[str] = None) -> Detector:
    """Build the detector of a config (a name, a path, or a config from load_config / validate_config).

    Args:
        cfg: validated config (a name or path is loaded first).
        seed: the weights' Generator seed (numpy.random.default_rng(seed), drawn in module order).
        dtype: float32 or float64 for every parameter (BN buffers included; counters stay int64).
        to_stage: build module_list only up to this stage (e.g. "map_to_bev_module").
    """
    if isinstance(cfg, (str, bytes)) or hasattr(cfg, "__fspath__"):
        cfg = _config.load_config(cfg)
    elif not isinstance(cfg, _config.ConfigDict):
        cfg = _config.validate_config(cfg)
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise InputError(f"dtype: expected float32 or float64, got {dtype}")
    rng = np.random.default_rng(seed)
    params = Params()
    params.add("global_step", np.zeros(1, np.int64), trainable=False)
    info = _model_info(cfg)
    names = list(STAGE_NAMES)
    if to_stage is not None:
        if to_stage not in names:
            raise InputError(f"to_stage: expected one of {names}, got {to_stage!r}")
        names = names[:names.index(to_stage) + 1]
    stages: List[Stage] = []
    for name in names:
        section = cfg["MODEL"][_SECTIONS[name]]
        cls = _stage_class(name, section["NAME"])
        stage = cls(section, params.scope(name), dict(info), rng=rng, dtype=dtype)
        stages.append(stage)
        if name in ("vfe", "backbone_3d"):
            info["num_point_features"] = stage.num_point_features
        if name == "backbone_3d":
            info["backbone_channels"] = getattr(stage, "backbone_channels", None)
        if name in ("map_to_bev_module", "backbone_2d"):
            info["num_bev_features"] = stage.num_bev_features
    return Detector(cfg, params, stages, info, dtype)


# ------------------------------------------------------------------------------------------------
# frame -> batch


def _range_gt_boxes(gt_boxes, point_cloud_range) -> np.ndarray:
    """(M', 8) float32: the gt boxes [x y z dx dy dz heading class] whose centre lies in the x / y range."""
    from ..data.calib import boxes_range_mask

    g = np.asarray(gt_boxes, np.float32).reshape(-1, 8)
    return g[boxes_range_mask(g[:, :7].astype(np.float64), point_cloud_range)]


def frame_sample(cfg, points: np.ndarray, points_mm: np.ndarray, calib=None, gt_boxes: Optional[np.ndarray] = None,
                 training: bool = False, aug_param: Optional[np.ndarray] = None) -> Dict[str, Any]:
    """One frame dict as data.dataset makes it, from points in our layout (N, 9), for config `cfg`:
    x / y range crop of both point sets (and of gt_boxes by centre), then the raw and the pseudo points
    voxelized separately with the config's voxel size and limits (MAX_NUMBER_OF_VOXELS train / test).

    Args:
        points, points_mm: (N1, 9), (N2, 9) [x, y, z, u, v, r, g, b, tag] raw and pseudo points.
        calib: the frame's data.calib.Calibration (the ResVC projection needs it).
        gt_boxes: (M, 8) [x, y, z, dx, dy, dz, heading, class 1..n] or None.
        aug_param: (3,) [rotation, flip, scale] of the augmentation applied (training; default identity).
    """
    from ..data.calib import range_mask
    from ..ops.voxelize import voxelize

    d = _config.derived(cfg)
    n_src = len(cfg["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["src_feature_list"])
    out: Dict[str, Any] = {}
    for key, pts in (("points", points), ("points_mm", points_mm)):
        pts = np.asarray(pts)
        if pts.ndim != 2 or pts.shape[1] != n_src:
            raise InputError(f"{key}: expected shape (N, {n_src}) in our point layout, got {pts.shape}")
        out[key] = np.ascontiguousarray(pts[range_mask(pts, d["point_cloud_range"])], dtype=np.float32)
    if calib is not None:
        out["calib"] = calib
    if gt_boxes is not None:
        out["gt_boxes"] = _range_gt_boxes(gt_boxes, d["point_cloud_range"])
    if training:
        out["aug_param"] = np.array([0.0, 0.0, 1.0]) if aug_param is None else np.asarray(aug_param, np.float64)
    max_voxels = d["max_number_of_voxels"]["train" if training else "test"]
    for suffix in ("", "_mm"):
        v, c, n = voxelize(out["points" + suffix], d["point_cloud_range"], d["voxel_size"],
                           d["max_points_per_voxel"], max_voxels)
        out["voxels" + suffix], out["voxel_coords" + suffix], out["voxel_num_points" + suffix] = v, c, n
    return out


def make_batch(samples: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """Collate frame dicts (frame_sample's or data.dataset's) into the batch the detector reads."""
    from ..data.dataset import collate

    return collate(list(samples))


def view_params(cfg) -> np.ndarray:
    """(T, 3) [rotation, flip, scale] of the T = DATA_CONFIG.ROT_NUM test-time views (DATA_CONFIG.X_TRANS:
    view t takes the t-th entry of world_rotation / world_flip / world_scaling; upstream_spec §1.5, where
    view 0 is NOT the identity: rotation 0.3, scale 0.98 as released)."""
    dc = cfg["DATA_CONFIG"]
    T = int(dc["ROT_NUM"])
    out = np.zeros((T, 3))
    out[:, 2] = 1.0
    keys = {"world_rotation": ("WORLD_ROT_ANGLE", 0), "world_flip": ("ALONG_AXIS_LIST", 1),
            "world_scaling": ("WORLD_SCALE_RANGE", 2)}
    for aug in dc["X_TRANS"]["AUG_CONFIG_LIST"]:
        key, col = keys[aug["NAME"]]
        out[:, col] = [float(v) for v in aug[key][:T]]
    out[:, 1] = out[:, 1] != 0
    return out


def frame_view_samples(cfg, points: np.ndarray, points_mm: np.ndarray, calib=None,
                       gt_boxes: Optional[np.ndarray] = None) -> List[Dict[str, Any]]:
    """The T test-time views of one frame (view_params): each view's raw and pseudo points rotated, flipped
    and scaled (data.augment.apply_world_points, the order upstream's X_TRANS applies), then frame_sample;
    every sample carries its `transform_param` (3,) (the ResVC projection undoes it) and the frame's
    untransformed gt_boxes (for evaluation and drawing)."""
    from ..data.augment import WorldParams, apply_world_points

    pcr = _config.derived(cfg)["point_cloud_range"]
    out = []
    for p in view_params(cfg):
        wp = WorldParams(float(p[0]), bool(p[1]), float(p[2]))
        s = frame_sample(cfg, apply_world_points(np.asarray(points, np.float64), wp).astype(np.float32),
                         apply_world_points(np.asarray(points_mm, np.float64), wp).astype(np.float32), calib)
        if gt_boxes is not None:
            s["gt_boxes"] = _range_gt_boxes(gt_boxes, pcr)
        s["transform_param"] = p.copy()
        out.append(s)
    return out


def make_view_batch(frames: Sequence[Sequence[Mapping[str, Any]]]) -> Dict[str, Any]:
    """Collate the views of B frames (frame_view_samples each) view-major: entry t * B + b is view t of
    frame b, batch_size B * T, num_views T, transform_param (B * T, 3). The first stages run every view as
    its own batch entry; the RoI head pools view i at iteration i (models.roi_head)."""
    if not frames:
        raise InputError("frames: expected at least one frame's views")
    T = len(frames[0])
    if any(len(f) != T for f in frames):
        raise InputError(f"frames: every frame needs the same number of views ({T})")
    batch = make_batch([frames[b][t] for t in range(T) for b in range(len(frames))])
    batch["num_views"] = T
    return batch


def synthetic_batch(cfg, seed: int = 0, indices: Sequence[int] = (0,), training: bool = False,
                    max_points: Optional[int] = None, max_points_mm: Optional[int] = None,
                    rng: Optional[np.random.Generator] = None) -> Dict[str, Any]:
    """A batch of data.synthetic frames `indices` of scene stream `seed` for config `cfg`.

    The pseudo points come from the rendered image and its true depth (the ideal depth completion),
    height cut and la_sampling2 (data.pseudo_points.frame_points). In training the pseudo points get
    upstream's random discard (INPUT_DISCARD_RATE) from `rng`. max_points / max_points_mm keep a random
    subset (from `rng`) of each in-range point set, for small test batches. Labels become gt_boxes
    (data.dataset.label_boxes; Van -> Car as USE_VAN).
    """
    from ..data import pseudo_points, synthetic
    from ..data.calib import range_mask
    from ..data.dataset import label_boxes

    if isinstance(cfg, (str, bytes)) or hasattr(cfg, "__fspath__"):
        cfg = _config.load_config(cfg)
    rng = np.random.default_rng([seed, 12345]) if rng is None else rng
    names = tuple(cfg["CLASS_NAMES"])
    pcr = _config.derived(cfg)["point_cloud_range"]
    samples = []
    for i in indices:
        f = synthetic.generate_frame(seed, int(i))
        raw, pseudo = pseudo_points.frame_points(f.points, f.depth, f.image, f.calib)
        raw, pseudo = raw[range_mask(raw, pcr)], pseudo[range_mask(pseudo, pcr)]
        if training:
            pseudo = pseudo_points.random_discard(pseudo, cfg["DATA_CONFIG"]["INPUT_DISCARD_RATE"], rng)
        if max_points is not None and raw.shape[0] > max_points:
            raw = raw[np.sort(rng.choice(raw.shape[0], max_points, replace=False))]
        if max_points_mm is not None and pseudo.shape[0] > max_points_mm:
            pseudo = pseudo[np.sort(rng.choice(pseudo.shape[0], max_points_mm, replace=False))]
        boxes, bnames = label_boxes(f.labels, f.calib, names, cfg["DATA_CONFIG"]["USE_VAN"])
        cls = np.array([names.index(n) + 1 for n in bnames], np.float64).reshape(-1, 1)
        gt = np.concatenate([boxes.reshape(-1, 7), cls], axis=1)
        s = frame_sample(cfg, raw, pseudo, f.calib, gt, training=training)
        s["frame_id"] = f"{int(i):06d}"
        samples.append(s)
    return make_batch(samples)


__all__ = ["Detector", "StageRun", "STAGE_NAMES", "build_detector", "frame_sample", "frame_view_samples", "make_batch",
           "make_view_batch", "synthetic_batch", "view_params"]
