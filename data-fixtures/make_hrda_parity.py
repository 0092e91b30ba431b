"""Writes the HRDA parity fixture of advent-models: the outputs of HRDA as lhoyer/HRDA builds it
(commit c370b5b: `HRDAEncoderDecoder` with `HRDAHead` over `DAFormerHead`, the scale attention,
and the MiT-B0 backbone, configured as `configs/hrda/gtaHR2csHR_hrda.py` and
`configs/_base_/models/daformer_sepaspp_mitb5.py` with mit_b0 in place of mit_b5 and the detail
crop half of each side), on a fixed input, every weight set by the formula of
make_deeplab_parity.py (imported from it), so that no weights are committed. The Rust test is
crates/advent-models/tests/hrda.rs.

HRDA is written against mmcv 1.x and mmseg 0.x, which do not install beside PyTorch 2.15. This
script runs the reference's own files unchanged (`decode_head.py`, `aspp_head.py`,
`sep_aspp_head.py`, `segformer_head.py`, `daformer_head.py`, `hrda_head.py`,
`segmentors/hrda_encoder_decoder.py`, `backbones/mix_transformer.py`) as modules of a stand-in
`mmseg` package whose framework parts (registries, `resize`, `add_prefix`, mmcv's `BaseModule`
and fp16 decorators, and the `EncoderDecoder` base class, of which HRDA uses the constructor and
`_decode_head_forward_test`) are written out below; `ConvModule` and
`DepthwiseSeparableConvModule` come from mmcv-lite 2.1.0. Run by hand, never in CI:

    mkdir -p /tmp/HRDA && git -C <HRDA clone> archive c370b5b mmseg configs | tar -x -C /tmp/HRDA
    /work/venv-torch/bin/python data-fixtures/make_hrda_parity.py /tmp/HRDA

It writes data-fixtures/parity/hrda.safetensors:
  input   f32 (1, 3, 64, 128)  u_i (make_deeplab_parity.py) of the name "input"
  fused   f64 (1, 5, 16, 32)   the training pass's fused logits (`_forward_train_features` then
                               `decode_head.forward`, as the reference's `forward_with_aux`), the
                               detail crop fixed at rows 8..40, columns 24..88, eval mode (no
                               dropout, BatchNorm's running statistics), float64
  detail  f64 (1, 5, 8, 16)    that pass's detail (HR) logits
  logits  f64 (1, 5, 64, 128)  inference (`encode_decode`: nine sliding detail crops, fused,
                               resized to the input)
and in the metadata (JSON strings): versions; state_dict ([[name, shape], ...] of the whole
segmentor, without `num_batches_tracked`); counts ([{encoder, classes, h, w, params, flops}]:
parameters of the segmentor, FLOPs of `encode_decode` on one image from FlopCounterMode).
"""

import os
import sys
import types
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from make_deeplab_parity import fill_by_formula, uniform, write_fixture  # noqa: E402

OUT = os.path.join(HERE, "parity", "hrda.safetensors")
COMMIT = "c370b5b0fe3c6238993435819f9a8f1518c413b5"
N, H, W, CLASSES = 1, 64, 128, 5
BOX = (8, 40, 24, 88)


class Registry(dict):
    def register_module(self):
        def add(cls):
            self[cls.__name__] = cls
            return cls

        return add

    def build(self, cfg):
        cfg = dict(cfg)
        return self[cfg.pop("type")](**cfg)


def module(name, **attrs):
    m = types.ModuleType(name)
    m.__path__ = []
    m.__dict__.update(attrs)
    sys.modules[name] = m
    return m


def run_file(checkout, rel, name):
    """Executes the reference file `rel` as the module `name` (so its relative imports resolve)."""
    path = os.path.join(checkout, rel)
    m = module(name)
    m.__package__ = name.rsplit(".", 1)[0]
    m.__file__ = path
    exec(compile(open(path).read(), path, "exec"), m.__dict__)
    return m


def load(checkout):
    class BaseModule(nn.Module):
        def __init__(self, init_cfg=None):
            super().__init__()

    identity = lambda *a, **k: (lambda f: f)  # noqa: E731
    module("mmcv.runner", BaseModule=BaseModule, auto_fp16=identity, force_fp32=identity, _load_checkpoint=None)

    def resize(input, size=None, scale_factor=None, mode="nearest", align_corners=None, warning=True):
        return F.interpolate(input, size, scale_factor, mode, align_corners)

    heads, segmentors, backbones = Registry(), Registry(), Registry()
    module("mmseg")
    module("mmseg.ops", resize=resize)
    module("mmseg.core", build_pixel_sampler=None, add_prefix=lambda d, p: {f"{p}.{k}": v for k, v in d.items()})
    module("mmseg.utils", get_root_logger=None)
    module("mmseg.models")
    module("mmseg.models.builder", HEADS=heads, SEGMENTORS=segmentors, BACKBONES=backbones,
           build_head=heads.build, build_loss=lambda cfg: None)
    module("mmseg.models.losses", accuracy=None)
    module("mmseg.models.backbones")
    module("mmseg.models.decode_heads")
    module("mmseg.models.decode_heads.isa_head", ISALayer=None)
    module("mmseg.models.segmentors")

    class EncoderDecoder(nn.Module):
        """The parts of mmseg's EncoderDecoder that HRDAEncoderDecoder uses."""

        with_neck = False
        with_auxiliary_head = False

        def __init__(self, backbone, decode_head, neck=None, auxiliary_head=None, train_cfg=None,
                     test_cfg=None, pretrained=None, init_cfg=None):
            super().__init__()
            self.backbone = backbone
            self.decode_head = heads.build(decode_head)
            self.align_corners = self.decode_head.align_corners
            self.num_classes = self.decode_head.num_classes
            self.test_cfg = test_cfg

        def _decode_head_forward_test(self, x, img_metas):
            return self.decode_head.forward_test(x, img_metas, self.test_cfg)

    module("mmseg.models.segmentors.encoder_decoder", EncoderDecoder=EncoderDecoder)
    d = "mmseg/models/decode_heads/"
    for f in ["decode_head", "aspp_head", "sep_aspp_head", "segformer_head", "daformer_head"]:
        run_file(checkout, d + f + ".py", "mmseg.models.decode_heads." + f)
    hed = run_file(checkout, "mmseg/models/segmentors/hrda_encoder_decoder.py",
                   "mmseg.models.segmentors.hrda_encoder_decoder")
    run_file(checkout, d + "hrda_head.py", "mmseg.models.decode_heads.hrda_head")
    mit = run_file(checkout, "mmseg/models/backbones/mix_transformer.py", "mmseg.models.backbones.mix_transformer")
    return hed, mit


def build(hed, mit, backbone, dims, classes, h, w):
    norm_cfg = dict(type="BN", requires_grad=True)
    decode_head = dict(
        type="HRDAHead", single_scale_head="DAFormerHead", attention_classwise=True, hr_loss_weight=0.1,
        in_channels=list(dims), in_index=[0, 1, 2, 3], channels=256, dropout_ratio=0.1, num_classes=classes,
        norm_cfg=norm_cfg, align_corners=False,
        decoder_params=dict(
            embed_dims=256, embed_cfg=dict(type="mlp", act_cfg=None, norm_cfg=None),
            embed_neck_cfg=dict(type="mlp", act_cfg=None, norm_cfg=None),
            fusion_cfg=dict(type="aspp", sep=True, dilations=(1, 6, 12, 18), pool=False,
                            act_cfg=dict(type="ReLU"), norm_cfg=norm_cfg)),
        loss_decode=dict(type="CrossEntropyLoss", use_sigmoid=False, loss_weight=1.0))
    return hed.HRDAEncoderDecoder(backbone=getattr(mit, backbone)(), decode_head=decode_head, scales=[1, 0.5],
                                  hr_crop_size=[h // 2, w // 2], feature_scale=0.5, crop_coord_divisible=8,
                                  hr_slide_inference=True, test_cfg=dict(mode="whole"))


def counts(hed, mit, backbone, dims, classes, h, w) -> dict:
    m = build(hed, mit, backbone, dims, classes, h, w).eval()
    params = sum(p.numel() for p in m.parameters())
    # On the CPU: the reference's sliding inference asserts on a tensor's value, which the
    # meta device cannot give.
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m.encode_decode(torch.zeros(1, 3, h, w), None)
    return dict(encoder=backbone, classes=classes, h=h, w=w, params=int(params), flops=int(fc.get_total_flops()))


def main() -> None:
    hed, mit = load(sys.argv[1])
    torch.manual_seed(0)
    b0, b5 = [32, 64, 160, 256], [64, 128, 320, 512]
    m = build(hed, mit, "mit_b0", b0, CLASSES, H, W)
    names = fill_by_formula(m)
    m = m.eval().double()
    x = torch.from_numpy(uniform("input", N * 3 * H * W).astype(np.float32).reshape(N, 3, H, W))
    hed.get_crop_bbox = lambda *a, **k: BOX
    with torch.no_grad():
        fused, _, detail = m.decode_head.forward(m._forward_train_features(x.double())[0])
        m.decode_head.reset_crop()
        logits = m.encode_decode(x.double(), None)
    tensors = {"input": x, "fused": fused, "detail": detail, "logits": logits}
    table = [counts(hed, mit, "mit_b0", b0, 19, 512, 1024), counts(hed, mit, "mit_b5", b5, 19, 512, 1024),
             counts(hed, mit, "mit_b0", b0, CLASSES, H, W)]
    versions = {"torch": torch.__version__, "HRDA": COMMIT}
    write_fixture(OUT, tensors, versions, names, table, {"box": list(BOX)})


if __name__ == "__main__":
    main()
