"""The trained weights bundled with the package (package data), the default of `detect` and `demo`.

One model per config that has one, beside it its model card and training log:
    tiny.npz            the `tiny` detector's parameters and buffers (a params-only cmfiou-ref checkpoint,
                        train.checkpoint format: pickle-free, sha256-verified, its config in the header)
    tiny.json           the model card: the exact training commands (the earlier runs under "phases",
                        first to last, then the final run's), the machine and the time they took, the
                        val AP after every epoch and the AP table on the held-out test scenes
                        (synthetic stream seed + train.loop.TEST_STREAM_OFFSET, never trained on)
    tiny_log.jsonl.gz   the training log (every loss term of every step, train.loop's log.jsonl);
                        tiny_phase<k>_log.jsonl.gz the earlier phases' logs
The weights were trained on synthetic scenes only (cmfiou_ref.data.synthetic); on real KITTI frames they
are a demonstration, not a KITTI model.

`default_checkpoint(cfg)` names the bundled checkpoint of a config that builds the bundled model's
detector (the packaged config, by name or from a copy of its file), else None: a config changed in
what makes the detector has no default weights (it would not be the detector that was trained), and
`detect.load_detector` then falls back to the config's seeded, untrained weights with a warning.
"""

from __future__ import annotations

import os
from typing import Optional

WEIGHTS_DIR = os.path.dirname(os.path.abspath(__file__))
BUNDLED = {"tiny": "tiny.npz"}  # config file stem -> checkpoint file in WEIGHTS_DIR


def default_checkpoint(cfg) -> Optional[str]:
    """The bundled checkpoint path of `cfg` (a validated config, as models.load_config returns), or None.

    A config qualifies when it is the packaged config of a bundled model in everything that makes the
    detector (CLASS_NAMES, DATA_CONFIG, MODEL; detect.check_checkpoint_config's comparison), whether
    it was loaded by name or from a copy of the file; OPTIMIZATION may differ. The checkpoint's own
    stored config is compared again when it loads.
    """
    from ..detect import config_dict, config_differences
    from ..models.config import CONFIG_NAMES, load_config

    mine = config_dict(cfg)
    for stem, name in BUNDLED.items():
        path = os.path.join(WEIGHTS_DIR, name)
        if stem in CONFIG_NAMES and os.path.isfile(path) and \
                config_differences(mine, config_dict(load_config(stem))) is None:
            return path
    return None


def model_card(name: str = "tiny") -> dict:
    """The model card (tiny.json) of the bundled weights of config `name`."""
    import json

    if name not in BUNDLED:
        raise ValueError(f"name: no bundled weights for config {name!r} (bundled: {sorted(BUNDLED)})")
    path = os.path.join(WEIGHTS_DIR, f"{name}.json")
    with open(path, encoding="utf-8") as f:
        return json.load(f)


__all__ = ["WEIGHTS_DIR", "BUNDLED", "default_checkpoint", "model_card"]
