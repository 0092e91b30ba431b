"""Writes the BiSeNetV2 parity fixture of advent-models: logits of mmsegmentation's BiSeNetV2
(backbone `mmseg.models.backbones.BiSeNetV2`, decode head and the four auxiliary heads
`FCNHead`, configured as `configs/_base_/models/bisenetv2.py`) on a fixed input, every weight
set by the formula of make_deeplab_parity.py (imported from it), so that no weights are
committed. The Rust test is crates/advent-models/tests/bisenetv2_parity.rs.

Run by hand, never in CI (it needs PyTorch and mmsegmentation):

    /work/venv-torch/bin/pip install mmsegmentation==1.2.2 mmcv-lite==2.1.0 mmengine ftfy regex scipy
    /work/venv-torch/bin/python data-fixtures/make_bisenetv2_parity.py

mmcv-lite has no compiled `mmcv.ops`; mmseg imports it for models this script never builds, so
a stub module stands in for it (any use of it raises).

It writes data-fixtures/parity/bisenetv2.safetensors:
  input      f32 (2, 3, 64, 96)   u_i (make_deeplab_parity.py) of the name "input"
  logits     f64 (2, 5, 64, 96)   the decode head's logits resized to the input as mmseg's
                                  EncoderDecoder does (bilinear, align_corners=False), eval
                                  mode, float64, 5 classes
  aux{i}     f64                  auxiliary head i's logits at its own stride (4, 8, 16, 32),
                                  before resizing
and in the metadata (JSON strings): versions; state_dict ([[name, shape], ...] without the
`num_batches_tracked` counters, names as in mmseg's EncoderDecoder: `backbone.*`,
`decode_head.*`, `auxiliary_head.{i}.*`); counts ([{classes, h, w, params, aux_params, flops}]:
parameters of backbone + decode head, of the auxiliary heads, and FLOPs of backbone + decode
head on one image from torch.utils.flop_counter.FlopCounterMode).
"""

import os
import sys
import types

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from make_deeplab_parity import fill_by_formula, uniform, write_fixture  # noqa: E402


def stub_mmcv_ops() -> None:
    m = types.ModuleType("mmcv.ops")

    def missing(name):
        if name.startswith("__"):
            raise AttributeError(name)

        def refuse(*_a, **_k):
            raise RuntimeError(f"mmcv.ops stub: {name} is not available in mmcv-lite")

        return type(name, (), {"__init__": refuse})

    m.__getattr__ = missing
    sys.modules["mmcv.ops"] = m


stub_mmcv_ops()
import mmseg  # noqa: E402
from mmseg.models.backbones.bisenetv2 import BiSeNetV2  # noqa: E402
from mmseg.models.decode_heads.fcn_head import FCNHead  # noqa: E402
from mmseg.models.utils import resize  # noqa: E402

OUT = os.path.join(HERE, "parity", "bisenetv2.safetensors")
BN = dict(type="BN", requires_grad=True)
# (in_channels, channels, in_index) of the four auxiliary heads, from the config.
AUX = [(16, 16, 1), (32, 64, 2), (64, 256, 3), (128, 1024, 4)]


class Segmentor(torch.nn.Module):
    """The parts of mmseg's EncoderDecoder the logits need, under its attribute names."""

    def __init__(self, classes: int):
        super().__init__()
        self.backbone = BiSeNetV2(norm_cfg=BN)
        self.decode_head = FCNHead(in_channels=128, in_index=0, channels=1024, num_convs=1, concat_input=False,
                                   dropout_ratio=0.1, num_classes=classes, norm_cfg=BN, align_corners=False)
        self.auxiliary_head = torch.nn.ModuleList([
            FCNHead(in_channels=i, channels=c, num_convs=2, num_classes=classes, in_index=k, norm_cfg=BN,
                    concat_input=False, align_corners=False) for i, c, k in AUX])

    def forward(self, x):
        feats = self.backbone(x)
        main = resize(self.decode_head(feats), size=x.shape[2:], mode="bilinear", align_corners=False)
        return main, [h(feats) for h in self.auxiliary_head]


def counts(classes: int, h: int, w: int) -> dict:
    m = Segmentor(classes).eval()
    n = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m.decode_head(m.backbone(torch.zeros(1, 3, h, w)))
    return dict(classes=classes, h=h, w=w, params=n(m.backbone) + n(m.decode_head), aux_params=n(m.auxiliary_head),
                flops=int(fc.get_total_flops()))


def main() -> None:
    torch.manual_seed(0)
    m = Segmentor(5)
    names = fill_by_formula(m)
    m = m.eval().double()
    x = torch.from_numpy(uniform("input", 2 * 3 * 64 * 96).astype(np.float32).reshape(2, 3, 64, 96))
    with torch.no_grad():
        logits, aux = m(x.double())
    tensors = {"input": x, "logits": logits, **{f"aux{i}": a for i, a in enumerate(aux)}}
    table = [counts(19, 512, 1024), counts(5, 64, 96), counts(11, 128, 256)]
    versions = {"torch": torch.__version__, "mmsegmentation": mmseg.__version__}
    write_fixture(OUT, tensors, versions, names, table)


if __name__ == "__main__":
    main()
