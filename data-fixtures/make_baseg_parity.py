"""Writes the BASeg parity fixture of advent-models: outputs of the authors' BASeg
(YangParky/BASeg at commit c7734f2, `model/baseg.py` and `model/resnet.py`; BASELINES.md says why
that commit and not the newest) on a fixed input, every weight set by the formula of
make_deeplab_parity.py (imported from it), so that no weights are committed. The Rust test is
crates/advent-models/tests/baseg.rs.

BASeg is not a package: this script imports its two model files from a checkout whose folder is
its argument, with a stand-in for `apex.amp` (only `register_float_function` is called) and with
`BASeg.canny` replaced by a fixed edge map, so that the fixture tests the network and not
OpenCV (advent-data's Canny has its own fixture). Run by hand, never in CI (it needs PyTorch):

    git clone https://github.com/YangParky/BASeg /tmp/BASeg && git -C /tmp/BASeg checkout c7734f2
    /work/venv-torch/bin/python data-fixtures/make_baseg_parity.py /tmp/BASeg

It writes data-fixtures/parity/baseg.safetensors:
  input   f32 (2, 3, 48, 64)  u_i (make_deeplab_parity.py) of the name "input"; at this size the
                              ceil-mode stem pool gives 13×17 and the stride-8 maps are 7×9
  canny   f32 (2, 1, 48, 64)  the edge map fed in place of cv2.Canny: 255 where u_i of the name
                              "canny" exceeds 0.6, else 0
  logits  f64 (2, 5, 48, 64)  BASeg(5)'s segmentation output (bilinear, align_corners=True, to
                              the input), eval mode, float64
  edge    f64 (2, 1, 48, 64)  its edge output, the same way
  aux     f64 (2, 5, 48, 64)  its auxiliary head on layer3, resized the same way (the training
                              branch's `aux`)
and in the metadata (JSON strings): versions; state_dict ([[name, shape], ...] without
`num_batches_tracked`); counts ([{classes, h, w, params, aux_params, flops}]: parameters of the
inference network (without `aux`), of `aux`, and FLOPs of the inference network on one image from
FlopCounterMode, which counts the context aggregation's matmul as well as the convs).
"""

import os
import sys
import types

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from make_deeplab_parity import fill_by_formula, uniform, write_fixture  # noqa: E402

OUT = os.path.join(HERE, "parity", "baseg.safetensors")
COMMIT = "c7734f2ad41dff4b3a95bfa0a74b5e84b68a68a9"
N, H, W = 2, 48, 64


def load(checkout: str):
    apex = types.ModuleType("apex")
    apex.amp = types.SimpleNamespace(register_float_function=lambda *a, **k: None)
    sys.modules["apex"] = apex
    if "cv2" not in sys.modules:
        try:
            import cv2  # noqa: F401
        except ImportError:
            sys.modules["cv2"] = types.ModuleType("cv2")
    sys.path.insert(0, checkout)
    from model.baseg import BASeg  # noqa: E402

    return BASeg


class Canny:
    """Stands in for `BASeg.canny`: the same map, whatever the input."""

    def __init__(self, edges):
        self.edges = edges

    def __call__(self, inp, size):  # not bound: an instance, not a function
        return self.edges.to(inp.dtype).expand(size[0], 1, size[2], size[3])


def aux_output(m, x):
    """The training branch's auxiliary output, which eval mode does not compute."""
    f = m.layer3(m.layer2(m.layer1(m.layer0(x))))
    return F.interpolate(m.aux(f), x.shape[2:], mode="bilinear", align_corners=True)


def counts(BASeg, classes: int, h: int, w: int) -> dict:
    m = BASeg(classes, layers=101, pretrained=False).eval()
    params = lambda pred: sum(p.numel() for n, p in m.named_parameters() if pred(n))  # noqa: E731
    BASeg.canny = Canny(torch.zeros(1, 1, h, w))
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(torch.zeros(1, 3, h, w))
    return dict(classes=classes, h=h, w=w, params=params(lambda n: not n.startswith("aux.")),
                aux_params=params(lambda n: n.startswith("aux.")), flops=int(fc.get_total_flops()))


def main() -> None:
    BASeg = load(sys.argv[1])
    torch.manual_seed(0)
    m = BASeg(5, layers=101, pretrained=False)
    names = fill_by_formula(m)
    m = m.eval().double()
    x = torch.from_numpy(uniform("input", N * 3 * H * W).astype(np.float32).reshape(N, 3, H, W))
    canny = torch.from_numpy((uniform("canny", N * H * W) > 0.6).astype(np.float32).reshape(N, 1, H, W) * 255.0)
    BASeg.canny = Canny(canny.double())
    with torch.no_grad():
        logits, edge = m(x.double())
        aux = aux_output(m, x.double())
    tensors = {"input": x, "canny": canny, "logits": logits, "edge": edge, "aux": aux}
    table = [counts(BASeg, 19, 512, 1024), counts(BASeg, 5, H, W), counts(BASeg, 11, 128, 256)]
    write_fixture(OUT, tensors, {"torch": torch.__version__, "BASeg": COMMIT}, names, table)


if __name__ == "__main__":
    main()
