"""The detector-level v^T J u check shared by tests/test_detector.py and tests/test_roi_head.py.

`DetectorDirections(det, vf, vfm, names, move_features)` flattens (voxel_features, voxel_features_mm, the
named parameters) into one vector theta and checks along phi with theta = theta0 + scale * phi, scale =
each block's RMS (0.1 for an all-zero block), so every block moves by about eps relative to its size.
`loss_at(phi)` sets the parameters and calls `evaluate(voxel_features, voxel_features_mm) -> (loss, d_out,
runs)`; `fwd` / `bwd` are gradcheck's pair (bwd: the hand-written backward of d_out scaled by dloss)."""

import numpy as np


def scaled(d, s):
    """A (nested dict of) gradient(s) times s."""
    return {k: scaled(v, s) for k, v in d.items()} if isinstance(d, dict) else d * s


class DetectorDirections:
    def __init__(self, det, evaluate, vf, vfm, names, move_features=True):
        self.det, self.evaluate, self.names = det, evaluate, list(names)
        self.vf, self.vfm = vf, vfm
        self.blocks = [vf, vfm] + [det.params[n] for n in self.names]
        self.theta0 = np.concatenate([a.ravel() for a in self.blocks])
        self.scale = np.concatenate([np.full(a.size, np.sqrt(np.mean(np.square(a))) or 0.1) for a in self.blocks])
        if not move_features:
            self.scale[:vf.size + vfm.size] = 0.0

    def loss_at(self, phi):
        th = self.theta0 + self.scale * phi
        vals, o = [], 0
        for a in self.blocks:
            vals.append(th[o:o + a.size].reshape(a.shape))
            o += a.size
        for n, v in zip(self.names, vals[2:]):
            np.copyto(self.det.params[n], v)
        return self.evaluate(vals[0], vals[1])

    def fwd(self, inp):
        return {"loss": np.array(self.loss_at(inp["phi"])[0])}

    def bwd(self, inp, dd):
        self.det.zero_grad()
        _, d, runs = self.loss_at(inp["phi"])
        g = self.det.backward(scaled(d, float(dd["loss"])), runs)
        parts = [g.get("voxel_features", np.zeros_like(self.vf)).ravel(),
                 g.get("voxel_features_mm", np.zeros_like(self.vfm)).ravel()]
        parts += [self.det.params.grads[n].ravel() for n in self.names]
        return {"phi": self.scale * np.concatenate(parts)}

    def start(self):
        return {"phi": np.zeros_like(self.theta0)}
