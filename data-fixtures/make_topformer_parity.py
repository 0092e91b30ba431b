"""Writes the TopFormer parity fixture of advent-models: logits of the authors' TopFormer-Base
(hustvl/TopFormer at commit cc0f436, backbone `mmseg/models/backbones/topformer.py`, configured
as `local_configs/topformer/topformer_base_1024x512_80k_2x8city.py`) with its `SimpleHead`, on a
fixed input, every weight set by the formula of make_deeplab_parity.py (imported from it), so
that no weights are committed. The Rust test is crates/advent-models/tests/topformer.rs.

TopFormer is written against mmcv 1.x and mmseg 0.x, which do not install beside PyTorch 2.15.
This script therefore runs the backbone file itself, unchanged, with its four framework
imports (`mmcv.runner.BaseModule`, `_load_checkpoint`, `mmseg.utils.get_root_logger`, the
`BACKBONES` registry) replaced by stand-ins; `mmcv.cnn.ConvModule` and `build_norm_layer` come
from mmcv-lite 2.1.0, which has them. `SimpleHead` needs mmseg 0.x's `BaseDecodeHead`; the few
lines it runs are written out below (`SimpleHead`, with the reference's names: `linear_fuse`,
`conv_seg`). Run by hand, never in CI (it needs PyTorch):

    git clone https://github.com/hustvl/TopFormer /tmp/TopFormer
    /work/venv-torch/bin/python data-fixtures/make_topformer_parity.py /tmp/TopFormer

It writes data-fixtures/parity/topformer.safetensors:
  input   f32 (2, 3, 96, 160)  u_i (make_deeplab_parity.py) of the name "input"; at this size the
                               1/64 token grid is 2×3 and most pooling windows overlap
  logits  f64 (2, 5, 96, 160)  the head's logits resized to the input as mmseg's EncoderDecoder
                               does (bilinear, align_corners=False), eval mode, float64
  tokens  f64 (2, 384, 2, 3)   the attention blocks' output (before the injection), the same
and in the metadata (JSON strings): versions; state_dict ([[name, shape], ...] without
`num_batches_tracked`, names as in mmseg's EncoderDecoder: `backbone.*`, `decode_head.*`);
counts ([{classes, head, h, w, params, flops}]: parameters of backbone + head, FLOPs of one
image from torch.utils.flop_counter.FlopCounterMode, for the Cityscapes head (128 channels)
and the ADE20K one (256)).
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

OUT = os.path.join(HERE, "parity", "topformer.safetensors")
COMMIT = "cc0f4369698bd813a0d8eefcdcf2d28d91080e21"
# local_configs/topformer/topformer_base*.py
CFGS = [[3, 1, 16, 1], [3, 4, 32, 2], [3, 3, 32, 1], [5, 3, 64, 2], [5, 3, 64, 1], [3, 3, 128, 2],
        [3, 3, 128, 1], [5, 6, 160, 2], [5, 6, 160, 1], [3, 6, 160, 1]]


def load_topformer(checkout: str):
    """The reference's `Topformer` class, its file run with stand-ins for the framework."""
    runner = types.ModuleType("mmcv.runner")
    runner.BaseModule = nn.Module
    runner._load_checkpoint = None
    sys.modules["mmcv.runner"] = runner
    utils = types.ModuleType("mmseg.utils")
    utils.get_root_logger = None
    sys.modules["mmseg.utils"] = utils
    path = os.path.join(checkout, "mmseg", "models", "backbones", "topformer.py")
    src = open(path).read().replace("from ..builder import BACKBONES", "")
    src = src.replace("@BACKBONES.register_module()", "")
    ns = {"__name__": "topformer"}
    exec(compile(src, path, "exec"), ns)
    return ns["Topformer"]


class SimpleHead(nn.Module):
    """The reference's `SimpleHead` as mmseg 0.x's `BaseDecodeHead` runs it: the three maps
    resized (bilinear) to the first and summed, 1×1 ConvModule (conv, BN, ReLU), Dropout2d,
    1×1 `conv_seg` with bias."""

    def __init__(self, channels: int, classes: int):
        super().__init__()
        from mmcv.cnn import ConvModule

        self.linear_fuse = ConvModule(channels, channels, 1, norm_cfg=dict(type="BN"), act_cfg=dict(type="ReLU"))
        self.dropout = nn.Dropout2d(0.1)
        self.conv_seg = nn.Conv2d(channels, classes, 1)

    def forward(self, xs):
        x = xs[0]
        for p in xs[1:]:
            x = x + F.interpolate(p, size=x.shape[2:], mode="bilinear", align_corners=False)
        return self.conv_seg(self.dropout(self.linear_fuse(x)))


class EncoderDecoder(nn.Module):
    def __init__(self, Topformer, head_channels: int, classes: int):
        super().__init__()
        self.backbone = Topformer(
            cfgs=CFGS, channels=[32, 64, 128, 160], out_channels=[None] + [head_channels] * 3,
            embed_out_indice=[2, 4, 6, 9], decode_out_indices=[1, 2, 3], depths=4, num_heads=8,
            c2t_stride=2, drop_path_rate=0.1, norm_cfg=dict(type="BN", requires_grad=True))
        self.decode_head = SimpleHead(head_channels, classes)

    def tokens(self, x):
        b = self.backbone
        return b.trans(b.ppa(b.tpm(x)))

    def forward(self, x):
        out = self.decode_head(self.backbone(x))
        return F.interpolate(out, size=x.shape[2:], mode="bilinear", align_corners=False)


def counts(Topformer, head: int, classes: int, h: int, w: int) -> dict:
    m = EncoderDecoder(Topformer, head, classes).eval()
    params = sum(p.numel() for p in m.parameters())
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(torch.zeros(1, 3, h, w))
    return dict(classes=classes, head=head, h=h, w=w, params=int(params), flops=int(fc.get_total_flops()))


def main() -> None:
    Topformer = load_topformer(sys.argv[1])
    torch.manual_seed(0)
    m = EncoderDecoder(Topformer, 128, 5)
    names = fill_by_formula(m)
    m = m.eval().double()
    x = torch.from_numpy(uniform("input", 2 * 3 * 96 * 160).astype(np.float32).reshape(2, 3, 96, 160))
    with torch.no_grad():
        logits = m(x.double())
        tokens = m.tokens(x.double())
    tensors = {"input": x, "logits": logits, "tokens": tokens}
    table = [counts(Topformer, 128, 19, 512, 1024), counts(Topformer, 256, 150, 512, 512),
             counts(Topformer, 128, 5, 96, 160), counts(Topformer, 128, 11, 128, 256)]
    write_fixture(OUT, tensors, {"torch": torch.__version__, "TopFormer": COMMIT}, names, table)


if __name__ == "__main__":
    main()
