"""Writes the DeepLabv3+ parity fixture of advent-models: logits of segmentation_models.pytorch's
DeepLabV3Plus on a fixed input, with every weight set by a formula that the Rust test
(crates/advent-models/tests/parity.rs) implements too, so that no weights are committed.

Run by hand, never in CI (it needs PyTorch):

    python -m venv /tmp/smp && /tmp/smp/bin/pip install torch segmentation-models-pytorch safetensors
    /tmp/smp/bin/python data-fixtures/make_deeplab_parity.py

It writes data-fixtures/parity/deeplabv3plus_resnet18.safetensors (about 1.5 MB):
  input        f32 (2, 3, 64, 96)   an image batch: u_i (below) of the name "input"
  logits       f64 (2, 5, 64, 96)   smp.DeepLabV3Plus("resnet18", encoder_weights=None,
                                    in_channels=3, classes=5) in eval mode, in float64
  wide_logits  f32 (2, 5, 32, 640)  the same model on u_i of the name "wide_input" (not stored),
                                    rounded to f32: its stride-16 map is 40 wide, so every
                                    ASPP rate (12, 24, 36) has taps inside it, where on the
                                    6 wide map of the first input only the centre tap counts
and in the safetensors metadata (all JSON strings):
  versions     torch, segmentation_models_pytorch, safetensors
  state_dict   [[name, shape], ...] of the model in state_dict order, without the
               BatchNorm `num_batches_tracked` counters (ints that eval mode never reads)
  counts       [{backbone, in_channels, classes, h, w, params, flops}, ...]: parameters
               (sum of numel over model.parameters()) and FLOPs of one image from
               torch.utils.flop_counter.FlopCounterMode, for a few configurations

The weight formula, for the tensor called `name` with n elements in row-major order:
  seed   = FNV-1a 64 of the UTF-8 bytes of name
  z_i    = mix(seed + (i + 1) * 0x9E3779B97F4A7C15)   (wrapping u64 arithmetic)
  mix(z) = z ^= z >> 30; z *= 0xBF58476D1CE4E5B9; z ^= z >> 27; z *= 0x94D049BB133111EB;
           z ^= z >> 31                               (SplitMix64's finaliser)
  u_i    = (z_i >> 11) * 2^-53 * 2 - 1                (in [-1, 1), exact in f64)
  value  = running_var: 1 + u/4; running_mean: u/10; rank-1 *.weight: 1 + u/4;
           rank-1 *.bias: u/10; rank-4 conv weight (Cout, Cin/g, kh, kw): u * sqrt(4.5 / (Cin/g*kh*kw));
           rank-3 (a positional embedding (1, C, L)): u; rank-2 (a linear weight (out, in)):
           u * sqrt(3 / in)
and each value is rounded to float32 (the Rust model holds f32 weights; the f64 reference
model is the f32 one converted with .double()).
"""

import json
import os

import numpy as np
import safetensors
import segmentation_models_pytorch as smp
import torch
from safetensors.torch import save_file
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "parity", "deeplabv3plus_resnet18.safetensors")

GOLDEN = np.uint64(0x9E3779B97F4A7C15)
M1 = np.uint64(0xBF58476D1CE4E5B9)
M2 = np.uint64(0x94D049BB133111EB)


def fnv1a64(name: str) -> np.uint64:
    h = 0xCBF29CE484222325
    for b in name.encode("utf-8"):
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return np.uint64(h)


def uniform(name: str, n: int) -> np.ndarray:
    """u_i in [-1, 1) for i in 0..n (float64)."""
    with np.errstate(over="ignore"):
        i = np.arange(1, n + 1, dtype=np.uint64)
        z = fnv1a64(name) + i * GOLDEN
        z ^= z >> np.uint64(30)
        z *= M1
        z ^= z >> np.uint64(27)
        z *= M2
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53 * 2.0 - 1.0


def value(name: str, shape) -> np.ndarray:
    n = int(np.prod(shape)) if len(shape) else 1
    u = uniform(name, n)
    if name.endswith("running_var"):
        v = 1.0 + u / 4.0
    elif name.endswith("running_mean"):
        v = u / 10.0
    elif len(shape) == 1 and name.endswith("weight"):
        v = 1.0 + u / 4.0
    elif len(shape) == 1 and name.endswith("bias"):
        v = u / 10.0
    elif len(shape) == 4:
        fan_in = shape[1] * shape[2] * shape[3]
        v = u * np.sqrt(4.5 / fan_in)
    elif len(shape) == 3:
        v = u  # positional embeddings (1, C, L)
    elif len(shape) == 2:
        v = u * np.sqrt(3.0 / shape[1])  # linear weights (out, in); no older fixture has one
    else:
        raise ValueError(f"no formula for {name} {shape}")
    return v.astype(np.float32).reshape(shape)


def fill_by_formula(m: torch.nn.Module, skip=lambda name: False) -> list:
    """Sets every state_dict entry of `m` but the BatchNorm counters (and those `skip` names)
    to its formula value; returns [[name, shape], ...] of those set, in state_dict order."""
    names = []
    with torch.no_grad():
        for name, t in m.state_dict().items():
            if name.endswith("num_batches_tracked") or skip(name):
                continue
            names.append([name, list(t.shape)])
            t.copy_(torch.from_numpy(value(name, tuple(t.shape))))
    return names


def write_fixture(out: str, tensors: dict, versions: dict, names: list, table: list, extra: dict = None) -> None:
    """Prints a summary of `tensors` and the counts `table`, then saves the tensors to `out` with
    the metadata `versions`, `state_dict` (`names`) and `counts` (`table`), and any `extra` keys,
    each as JSON."""
    for k, t in tensors.items():
        print(k, tuple(t.shape), "max |v|", float(t.abs().max()), "std", float(t.std()))
    for row in table:
        print(row)
    meta = {"versions": json.dumps(versions), "state_dict": json.dumps(names), "counts": json.dumps(table)}
    meta.update({k: json.dumps(v) for k, v in (extra or {}).items()})
    os.makedirs(os.path.dirname(out), exist_ok=True)
    save_file({k: t.contiguous() for k, t in tensors.items()}, out, metadata=meta)
    print("wrote", out, os.path.getsize(out), "bytes")


def model(backbone: str, in_channels: int, classes: int) -> torch.nn.Module:
    return smp.DeepLabV3Plus(backbone, encoder_weights=None, in_channels=in_channels, classes=classes)


def counts(backbone: str, in_channels: int, classes: int, h: int, w: int) -> dict:
    m = model(backbone, in_channels, classes).eval()
    params = sum(p.numel() for p in m.parameters())
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(torch.zeros(1, in_channels, h, w))
    return dict(backbone=backbone, in_channels=in_channels, classes=classes, h=h, w=w,
                params=int(params), flops=int(fc.get_total_flops()))


def main() -> None:
    torch.manual_seed(0)
    m = model("resnet18", 3, 5)
    names = fill_by_formula(m)
    m = m.eval().double()
    # The image: u_i of the name "input", as f32.
    x = torch.from_numpy(uniform("input", 2 * 3 * 64 * 96).astype(np.float32).reshape(2, 3, 64, 96))
    wide = torch.from_numpy(uniform("wide_input", 2 * 3 * 32 * 640).astype(np.float32).reshape(2, 3, 32, 640))
    with torch.no_grad():
        logits = m(x.double())
        wide_logits = m(wide.double()).float()
    for name, t in [("logits", logits), ("wide_logits", wide_logits)]:
        print(name, tuple(t.shape), "max |logit|", float(t.abs().max()), "std", float(t.std()))

    table = [
        counts("resnet18", 3, 23, 128, 256),
        counts("resnet18", 3, 5, 64, 96),
        counts("resnet34", 9, 5, 64, 96),
        counts("resnet50", 3, 23, 128, 256),
    ]
    for row in table:
        print(row)
    meta = {
        "versions": json.dumps({"torch": torch.__version__, "segmentation_models_pytorch": smp.__version__,
                                "safetensors": safetensors.__version__}),
        "state_dict": json.dumps(names),
        "counts": json.dumps(table),
    }
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    tensors = {"input": x.contiguous(), "logits": logits.contiguous(), "wide_logits": wide_logits.contiguous()}
    save_file(tensors, OUT, metadata=meta)
    print("wrote", OUT, os.path.getsize(OUT), "bytes")


if __name__ == "__main__":
    main()
