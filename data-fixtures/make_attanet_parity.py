"""Writes the AttaNet parity fixture of advent-models: logits of the authors' AttaNet
(songqi-github/AttaNet, `AttaNet.py` and `backbone.py` at commit
7ccb67b66064f47dadfa446f1e8b4250805c8fe4) on a fixed input, every weight set by the formula of
make_deeplab_parity.py (imported from it), so that no weights are committed. The Rust test is
crates/advent-models/tests/attanet.rs.

AttaNet is not a package: this script imports those two files from a checkout whose folder is
its argument. Run by hand, never in CI (it needs PyTorch):

    git clone https://github.com/songqi-github/AttaNet /tmp/AttaNet
    /work/venv-torch/bin/python data-fixtures/make_attanet_parity.py /tmp/AttaNet

`backbone.ResNet18()` loads ImageNet weights from a local file by default; the script builds it
with `pretrained=False` instead. The ResNet's `fc` (unused by AttaNet's forward) keeps PyTorch's
initialisation and is left out of the recorded names and counts.

It writes data-fixtures/parity/attanet.safetensors:
  input      f32 (2, 3, 64, 96)   u_i (make_deeplab_parity.py) of the name "input"
  logits     f64 (2, 5, 64, 96)   AttaNet(5)'s main output (bilinear, align_corners=True, to the
                                  input), eval mode, float64
  aux1, aux2 f64 (2, 5, 64, 96)   its two auxiliary outputs, the same way
and in the metadata (JSON strings): versions; state_dict ([[name, shape], ...] without
`num_batches_tracked` and `head.resnet.fc.*`); counts ([{classes, h, w, params, aux_params,
flops}]: parameters of the inference network (no fc, no auxiliary outputs), of the two auxiliary
outputs, and FLOPs of the inference network on one image from FlopCounterMode, which counts the
strip attention's batched products as well as the convs).
"""

import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from make_deeplab_parity import fill_by_formula, uniform, write_fixture  # noqa: E402

OUT = os.path.join(HERE, "parity", "attanet.safetensors")
COMMIT = "7ccb67b66064f47dadfa446f1e8b4250805c8fe4"


def load_reference(checkout: str):
    sys.path.insert(0, checkout)
    import backbone  # noqa: E402

    resnet18 = backbone.ResNet18
    backbone.ResNet18 = lambda *a, **k: resnet18(pretrained=False)
    from AttaNet import AttaNet  # noqa: E402

    return AttaNet


def inference(m, x):
    """The main output alone, as the reference's forward computes it."""
    out, _, _ = m.head(x)
    return F.interpolate(m.conv_out(out), x.shape[2:], mode="bilinear", align_corners=True)


def counts(AttaNet, classes: int, h: int, w: int) -> dict:
    m = AttaNet(classes).eval()
    params = lambda pred: sum(p.numel() for n, p in m.named_parameters() if pred(n))  # noqa: E731
    is_aux = lambda n: n.startswith("conv_out1.") or n.startswith("conv_out2.")  # noqa: E731
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        inference(m, torch.zeros(1, 3, h, w))
    return dict(classes=classes, h=h, w=w, params=params(lambda n: "resnet.fc." not in n and not is_aux(n)),
                aux_params=params(is_aux), flops=int(fc.get_total_flops()))


def main() -> None:
    AttaNet = load_reference(sys.argv[1])
    torch.manual_seed(0)
    m = AttaNet(5)
    names = fill_by_formula(m, skip=lambda name: ".resnet.fc." in name)
    m = m.eval().double()
    x = torch.from_numpy(uniform("input", 2 * 3 * 64 * 96).astype(np.float32).reshape(2, 3, 64, 96))
    with torch.no_grad():
        logits, aux1, aux2 = m(x.double())
    tensors = {"input": x, "logits": logits, "aux1": aux1, "aux2": aux2}
    table = [counts(AttaNet, 19, 512, 1024), counts(AttaNet, 5, 64, 96), counts(AttaNet, 11, 128, 256)]
    write_fixture(OUT, tensors, {"torch": torch.__version__, "AttaNet": COMMIT}, names, table)


if __name__ == "__main__":
    main()
