"""The twin's HeightCompression and BaseBEVBackbone (upstream_spec.md §2.1 end, §3.1), torch.nn.

BaseBEVBackbone keeps upstream's module layout, so its state_dict keys are upstream's:
blocks.i = [ZeroPad2d(1), Conv2d(3, stride s_i, no bias), BN, ReLU] + LAYER_NUMS[i] x [Conv2d(3, p1), BN,
ReLU] (conv/BN at 1,2, 4,5, 7,8, ...); deblocks.i = [ConvTranspose2d(k = s = UPSAMPLE_STRIDES[i]), BN,
ReLU]; output = the deblocks' outputs concatenated on channels. BatchNorm2d eps 1e-3, momentum 0.01.
"""

from __future__ import annotations

from ._torch import torch

nn = torch.nn


def height_compression(encoded):
    """spconv tensor (B, C, D, H, W) dense -> (B, C * D, H, W), channel c * D + z (OpenPCDet)."""
    dense = encoded.dense()
    B, C, D, H, W = dense.shape
    return dense.reshape(B, C * D, H, W)


class BaseBEVBackbone(nn.Module):
    def __init__(self, model_cfg: dict, input_channels: int):
        super().__init__()
        layer_nums = list(model_cfg["LAYER_NUMS"])
        strides = list(model_cfg["LAYER_STRIDES"])
        filters = list(model_cfg["NUM_FILTERS"])
        up_strides = list(model_cfg["UPSAMPLE_STRIDES"])
        up_filters = list(model_cfg["NUM_UPSAMPLE_FILTERS"])
        c_in = [input_channels] + filters[:-1]
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        for i, n in enumerate(layer_nums):
            layers = [nn.ZeroPad2d(1), nn.Conv2d(c_in[i], filters[i], 3, stride=strides[i], padding=0, bias=False),
                      nn.BatchNorm2d(filters[i], eps=1e-3, momentum=0.01), nn.ReLU()]
            for _ in range(n):
                layers += [nn.Conv2d(filters[i], filters[i], 3, padding=1, bias=False),
                           nn.BatchNorm2d(filters[i], eps=1e-3, momentum=0.01), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            s = up_strides[i]
            self.deblocks.append(nn.Sequential(
                nn.ConvTranspose2d(filters[i], up_filters[i], s, stride=s, bias=False),
                nn.BatchNorm2d(up_filters[i], eps=1e-3, momentum=0.01), nn.ReLU()))
        self.num_bev_features = sum(up_filters)

    def forward(self, spatial_features):
        x = spatial_features
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1) if len(ups) > 1 else ups[0]
