"""Writes the SeaFormer parity fixture of advent-models: logits of the authors' SeaFormer-Base
and -Small (fudan-zvg/SeaFormer at commit 9718d05, `seaformer-seg/mmseg/models/backbones/
seaformer.py` and `decode_heads/light_head.py`, configured as `local_configs/seaformer/
seaformer_{base,small}.py`), on a fixed input, every weight set by the formula of
make_deeplab_parity.py (imported from it), so that no weights are committed. The Rust test is
crates/advent-models/tests/seaformer.rs.

SeaFormer is written against mmcv 1.x and mmseg 0.x, which do not install beside PyTorch 2.15.
This script runs the two files themselves, unchanged, with their framework imports
(`mmcv.runner._load_checkpoint`, `mmseg.utils.get_root_logger`, `mmseg.ops.resize`, the
registries, mmseg 0.x's `BaseDecodeHead`) replaced by stand-ins; `mmcv.cnn.ConvModule` and
`build_norm_layer` come from mmcv-lite 2.1.0. The stand-in `BaseDecodeHead` does what mmseg
0.x's does for this head: it keeps `in_channels`, `channels`, `norm_cfg`, `act_cfg` (ReLU),
selects the inputs of `in_index` ("multiple_select") and ends in `cls_seg` (Dropout2d, then
the 1×1 `conv_seg` with bias). Run by hand, never in CI (it needs PyTorch):

    git clone https://github.com/fudan-zvg/SeaFormer /tmp/SeaFormer
    /work/venv-torch/bin/python data-fixtures/make_seaformer_parity.py /tmp/SeaFormer

It writes data-fixtures/parity/seaformer.safetensors:
  input         f32 (2, 3, 96, 160)  u_i (make_deeplab_parity.py) of the name "input"; the 1/64
                                     map is 2×3, the 1/32 map 3×5 (odd: the positional
                                     embeddings are resized from 16 to 2, 3 and 5)
  base_logits   f64 (2, 5, 96, 160)  SeaFormer-Base's logits resized to the input as mmseg's
                                     EncoderDecoder does (bilinear, align_corners=False), eval
                                     mode, float64
  small_logits  f64 (2, 5, 96, 160)  the same of SeaFormer-Small
and in the metadata (JSON strings): versions; state_dict and small_state_dict ([[name, shape],
...] without `num_batches_tracked`, mmseg's EncoderDecoder names `backbone.*`,
`decode_head.*`); counts ([{variant, classes, h, w, params, flops}]: parameters of backbone +
head, FLOPs of one image from torch.utils.flop_counter.FlopCounterMode).
"""

import os
import sys
import types

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from make_deeplab_parity import fill_by_formula, uniform, write_fixture  # noqa: E402

OUT = os.path.join(HERE, "parity", "seaformer.safetensors")
COMMIT = "9718d05b6e70d0561dda7c052b8457feed74d4d9"
# local_configs/seaformer/seaformer_{base,small}.py
VARIANTS = {
    "base": dict(
        cfgs=[[[3, 1, 16, 1], [3, 4, 32, 2], [3, 3, 32, 1]], [[5, 3, 64, 2], [5, 3, 64, 1]],
              [[3, 3, 128, 2], [3, 3, 128, 1]], [[5, 4, 192, 2]], [[3, 6, 256, 2]]],
        channels=[16, 32, 64, 128, 192, 256], depths=[4, 4], key_dims=[16, 24], emb_dims=[192, 256],
        num_heads=8, head=dict(in_channels=[64, 192, 256], channels=160, embed_dims=[128, 160])),
    "small": dict(
        cfgs=[[[3, 1, 16, 1], [3, 4, 24, 2], [3, 3, 24, 1]], [[5, 3, 48, 2], [5, 3, 48, 1]],
              [[3, 3, 96, 2], [3, 3, 96, 1]], [[5, 4, 160, 2]], [[3, 6, 192, 2]]],
        channels=[16, 24, 48, 96, 160, 192], depths=[3, 3], key_dims=[16, 24], emb_dims=[160, 192],
        num_heads=6, head=dict(in_channels=[48, 160, 192], channels=128, embed_dims=[96, 128])),
}


class BaseDecodeHead(nn.Module):
    """What mmseg 0.x's BaseDecodeHead does for LightHead (see the module docstring)."""

    def __init__(self, in_channels, channels, num_classes, in_index, dropout_ratio=0.1, norm_cfg=None,
                 input_transform=None, align_corners=False):
        super().__init__()
        self.in_channels, self.channels, self.in_index = in_channels, channels, in_index
        self.norm_cfg, self.act_cfg = norm_cfg, dict(type="ReLU")
        self.conv_seg = nn.Conv2d(channels, num_classes, kernel_size=1)
        self.dropout = nn.Dropout2d(dropout_ratio)

    def _transform_inputs(self, inputs):
        return [inputs[i] for i in self.in_index]

    def cls_seg(self, feat):
        return self.conv_seg(self.dropout(feat))


def load(checkout: str):
    """The reference's `SeaFormer` and `LightHead` classes, their files run with stand-ins."""
    runner = types.ModuleType("mmcv.runner")
    runner._load_checkpoint = None
    sys.modules["mmcv.runner"] = runner
    for name in ["mmseg", "mmseg.utils", "mmseg.ops", "mmseg.models", "mmseg.models.utils"]:
        sys.modules[name] = types.ModuleType(name)
    sys.modules["mmseg.utils"].get_root_logger = None
    sys.modules["mmseg.ops"].resize = None
    sys.modules["mmseg.models.utils"].__all__ = []
    root = os.path.join(checkout, "seaformer-seg", "mmseg", "models")
    out = {}
    for rel, cls, registry in [("backbones/seaformer.py", "SeaFormer", "BACKBONES"),
                               ("decode_heads/light_head.py", "LightHead", "HEADS")]:
        path = os.path.join(root, rel)
        src = open(path).read().replace(f"from ..builder import {registry}", "")
        src = src.replace("from .decode_head import BaseDecodeHead", "")
        src = src.replace(f"@{registry}.register_module()", "")
        ns = {"__name__": cls, "BaseDecodeHead": BaseDecodeHead}
        exec(compile(src, path, "exec"), ns)
        out[cls] = ns[cls]
    return out["SeaFormer"], out["LightHead"]


class EncoderDecoder(nn.Module):
    def __init__(self, SeaFormer, LightHead, variant: str, classes: int):
        super().__init__()
        v = VARIANTS[variant]
        bn = dict(type="BN", requires_grad=True)
        self.backbone = SeaFormer(cfgs=v["cfgs"], channels=v["channels"], key_dims=v["key_dims"],
                                  emb_dims=v["emb_dims"], depths=v["depths"], num_heads=v["num_heads"],
                                  drop_path_rate=0.1, norm_cfg=bn)
        h = v["head"]
        self.decode_head = LightHead(embed_dims=h["embed_dims"], is_dw=True, in_channels=h["in_channels"],
                                     in_index=[0, 1, 2], channels=h["channels"], dropout_ratio=0.1,
                                     num_classes=classes, norm_cfg=bn, align_corners=False)

    def forward(self, x):
        out = self.decode_head(self.backbone(x))
        return F.interpolate(out, size=x.shape[2:], mode="bilinear", align_corners=False)


def counts(classes_, variant: str, classes: int, h: int, w: int) -> dict:
    m = EncoderDecoder(*classes_, variant, classes).eval()
    params = sum(p.numel() for p in m.parameters())
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(torch.zeros(1, 3, h, w))
    return dict(variant=variant, classes=classes, h=h, w=w, params=int(params), flops=int(fc.get_total_flops()))


def main() -> None:
    classes_ = load(sys.argv[1])
    torch.manual_seed(0)
    x = torch.from_numpy(uniform("input", 2 * 3 * 96 * 160).astype(np.float32).reshape(2, 3, 96, 160))
    tensors = {"input": x}
    names = {}
    for variant in ["base", "small"]:
        m = EncoderDecoder(*classes_, variant, 5)
        names[variant] = fill_by_formula(m)
        m = m.eval().double()
        with torch.no_grad():
            tensors[f"{variant}_logits"] = m(x.double())
    table = [counts(classes_, "base", 19, 512, 1024), counts(classes_, "base", 150, 512, 512),
             counts(classes_, "small", 19, 512, 1024), counts(classes_, "small", 150, 512, 512),
             counts(classes_, "base", 5, 96, 160), counts(classes_, "small", 5, 96, 160)]
    write_fixture(OUT, tensors, {"torch": torch.__version__, "SeaFormer": COMMIT}, names["base"], table,
                  extra={"small_state_dict": names["small"]})


if __name__ == "__main__":
    main()
