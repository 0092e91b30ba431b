"""Writes the `model.init` fixtures of advent-models: PyTorch-written weight files in
torchvision's and segmentation_models.pytorch's own names and `torch.save` format, and the
logits smp computes with them, so that loading them by name is checked against PyTorch.

Run by hand, never in CI (it needs PyTorch):

    python -m venv /tmp/pt && /tmp/pt/bin/pip install torch torchvision segmentation-models-pytorch safetensors
    /tmp/pt/bin/python data-fixtures/make_init_fixture.py

A ResNet-18 has 11.7 M parameters (45 MB), too large to commit. So every weight below is a
real one of torchvision's `resnet18()` (its own random initialisation, seed 0) and of smp's
`DeepLabV3Plus("resnet18", classes=5)`, with every channel dimension of 8 or more cut to its
first eighth (64 -> 8, 304 -> 38; 3 input channels and 5 classes stay): exactly the shapes of
the Rust model at `width = 0.125` (`max(1, round(c / 8))` channels). The cut PyTorch model is
run as it is (the depthwise convs' `groups` follow their channels), so its logits are smp's
forward over those weights. BatchNorm statistics and affine parameters are drawn at random
(torchvision's are 0/1) so that loading them is visible in the logits.

It writes, under data-fixtures/init/ (about 0.5 MB in all):
  resnet18_w8.pth          torch.save of the cut torchvision resnet18 state_dict: `conv1.weight`,
                           `layer1.0.bn1.running_mean`, ..., `fc.weight`, `fc.bias` and the
                           int64 `num_batches_tracked` counters, as torchvision names them
  deeplabv3plus_w8.pth     torch.save of the cut smp DeepLabV3Plus state_dict (full model:
                           `encoder.*`, `decoder.*`, `segmentation_head.*`); its encoder is the
                           resnet18 above
  reference.safetensors    input (1, 3, 64, 96) and input9 (1, 9, 64, 96), f32, N(0, 1), seed 1
                           logits (1, 5, 64, 96): smp's model in eval mode on `input`
                           logits9 (1, 5, 64, 96): the same model after smp's
                             `patch_first_conv(model, 9, pretrained=True)` (what smp does with
                             pretrained weights and in_channels=9), on `input9`
                           conv1_9 (8, 9, 7, 7): that patched first conv's weight
                           layer4 (1, 64, 2, 3): the cut torchvision resnet18's layer4 output
                             on `input` (eval mode)
                           metadata: versions of torch, torchvision, smp
  tiny_state_dict.pth      torch.save of a three-entry state_dict in torchvision's names
                           (conv1.weight (2, 3, 1, 1), bn1.running_mean (2), the int64
                           bn1.num_batches_tracked): the seed of advent-fuzz's `pth` target
"""

import copy
import json
import os

import segmentation_models_pytorch as smp
import torch
import torchvision
from safetensors.torch import save_file
from segmentation_models_pytorch.encoders._utils import patch_first_conv

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "init")
DIVISOR = 8


def cut(c: int) -> int:
    """The Rust model's channel count at width 1/8: max(1, round(c / 8))."""
    return max(1, int(c / DIVISOR + 0.5))


def cut_tensor(t: torch.Tensor) -> torch.Tensor:
    """`t` with each of its first two dimensions of 8 or more cut to its first eighth."""
    if t.dim() == 0:
        return t.clone()
    index = tuple(slice(0, cut(n) if n >= 8 and d < 2 else n) for d, n in enumerate(t.shape))
    return t[index].clone().contiguous()


def randomise_norms(model: torch.nn.Module, gen: torch.Generator) -> None:
    """BatchNorm statistics and affine parameters away from 0/1."""
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            with torch.no_grad():
                m.running_mean.copy_(0.1 * torch.randn(n, generator=gen))
                m.running_var.copy_(1.0 + 0.5 * torch.rand(n, generator=gen))
                m.weight.copy_(1.0 + 0.1 * torch.randn(n, generator=gen))
                m.bias.copy_(0.1 * torch.randn(n, generator=gen))
                m.num_batches_tracked.fill_(7)


def cut_model(model: torch.nn.Module) -> None:
    """Cuts every parameter and buffer of `model` in place; depthwise convs keep groups = C."""
    for m in model.modules():
        if isinstance(m, torch.nn.Conv2d):
            depthwise = m.groups > 1 and m.groups == m.in_channels
            m.weight = torch.nn.Parameter(cut_tensor(m.weight.detach()))
            if m.bias is not None:
                m.bias = torch.nn.Parameter(cut_tensor(m.bias.detach()))
            m.out_channels, m.in_channels = m.weight.shape[0], m.weight.shape[1] * (m.weight.shape[0] if depthwise else 1)
            if depthwise:
                m.groups = m.weight.shape[0]
        elif isinstance(m, torch.nn.BatchNorm2d):
            m.weight = torch.nn.Parameter(cut_tensor(m.weight.detach()))
            m.bias = torch.nn.Parameter(cut_tensor(m.bias.detach()))
            m.running_mean = cut_tensor(m.running_mean)
            m.running_var = cut_tensor(m.running_var)
            m.num_features = m.weight.shape[0]
        elif isinstance(m, torch.nn.Linear):
            # fc: 1000 outputs stay, its inputs follow layer4.
            m.weight = torch.nn.Parameter(m.weight.detach()[:, : cut(m.in_features)].clone().contiguous())
            m.in_features = m.weight.shape[1]


def main() -> None:
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)

    resnet = torchvision.models.resnet18()
    randomise_norms(resnet, gen)
    model = smp.DeepLabV3Plus("resnet18", encoder_weights=None, in_channels=3, classes=5)
    randomise_norms(model, gen)
    # smp's ResNetEncoder drops `fc.*` and loads the rest strictly.
    model.encoder.load_state_dict(resnet.state_dict())
    assert torch.equal(model.encoder.layer4[1].bn2.running_var, resnet.layer4[1].bn2.running_var)

    cut_model(resnet)
    cut_model(model)
    resnet.eval()
    model.eval()
    torch.save(resnet.state_dict(), os.path.join(OUT, "resnet18_w8.pth"))
    torch.save(model.state_dict(), os.path.join(OUT, "deeplabv3plus_w8.pth"))

    inputs = torch.Generator().manual_seed(1)
    x = torch.randn(1, 3, 64, 96, generator=inputs)
    x9 = torch.randn(1, 9, 64, 96, generator=inputs)
    with torch.no_grad():
        logits = model(x)
        f = resnet
        y = f.maxpool(f.relu(f.bn1(f.conv1(x))))
        layer4 = f.layer4(f.layer3(f.layer2(f.layer1(y))))
        model9 = copy.deepcopy(model)
        patch_first_conv(model9.encoder, 9, pretrained=True)
        logits9 = model9(x9)
    tensors = {
        "input": x,
        "input9": x9,
        "logits": logits.contiguous(),
        "logits9": logits9.contiguous(),
        "conv1_9": model9.encoder.conv1.weight.detach().contiguous(),
        "layer4": layer4.contiguous(),
    }
    tiny = {
        "conv1.weight": torch.arange(6, dtype=torch.float32).reshape(2, 3, 1, 1) / 10,
        "bn1.running_mean": torch.tensor([0.5, -0.5]),
        "bn1.num_batches_tracked": torch.tensor(3),
    }
    torch.save(tiny, os.path.join(OUT, "tiny_state_dict.pth"))
    versions = {"torch": torch.__version__, "torchvision": torchvision.__version__, "smp": smp.__version__}
    save_file(tensors, os.path.join(OUT, "reference.safetensors"), metadata={"versions": json.dumps(versions)})
    for name, t in tensors.items():
        print(f"{name:10} {tuple(t.shape)}")
    print("state_dict entries:", len(resnet.state_dict()), "(resnet18),", len(model.state_dict()), "(deeplab)")


if __name__ == "__main__":
    main()
