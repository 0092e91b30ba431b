"""PyTorch twins of `advent-cli bench --preset paper --set model.arch=ARCH --set
lsm.enabled=false --set reg.kind=none` for the convolutional baselines, at batch B, 3x128x256,
23 classes:
- `bisenetv2`: mmsegmentation 1.2.2's BiSeNetV2 (backbone, decode head and the four auxiliary
  heads of its default config, as data-fixtures/make_bisenetv2_parity.py builds them), trained
  with cross-entropy on the main logits and on each auxiliary head's (resized bilinearly to the
  label), weight 1 each;
- `attanet`: the authors' AttaNet (songqi-github/AttaNet, a checkout given by --attanet; its
  ResNet-18 built without ImageNet weights), trained with OHEM cross-entropy (threshold 0.7, at
  least H*W/2 pixels, as its train.py) on its three outputs;
- `topformer`: the authors' TopFormer-Base (hustvl/TopFormer, a checkout given by --topformer),
  with the Cityscapes config's 128-channel SimpleHead, as data-fixtures/make_topformer_parity.py
  builds it, trained with cross-entropy;
- `seaformer`: the authors' SeaFormer-Base (fudan-zvg/SeaFormer, a checkout given by
  --seaformer) with its light head, as data-fixtures/make_seaformer_parity.py builds it, trained
  with cross-entropy;
- `baseg`: the authors' BASeg (YangParky/BASeg at c7734f2, a checkout given by --baseg) as
  data-fixtures/make_baseg_parity.py loads it, its `canny` given cv2.Canny(10, 100) of the
  de-normalised frame (as advent-data's runs in our forward), trained with its
  JointEdgeSegLoss as the Cityscapes config weights it (image-weighted cross-entropy summed over
  the images, 0.4 x the auxiliary cross-entropy, 8 x 20 x bce2d against the label boundaries,
  which are made once, outside the timed step, by the reference's onehot_to_binary_edges);
- `hrda`: the authors' HRDA with MiT-B0 (lhoyer/HRDA at c370b5b, a checkout given by --hrda) as
  data-fixtures/make_hrda_parity.py builds it (detail crop half of each side), trained with
  0.9 x CE(fused) + 0.1 x CE(detail on the crop's labels) through its `_forward_train_features`
  and `decode_head.forward`; inference is its `encode_decode` (nine sliding detail crops).
The training step is a train-mode forward, the loss, backward, Adam lr 3e-4 with weight decay
1e-4 off BatchNorm and biases; inference is the main output alone in eval mode on one image, at
the input size. CPU, as many threads as cores; median of the timed repetitions after one
warm-up. Peak memory: run it under `/usr/bin/time -f %M`.

    pip install torch mmsegmentation==1.2.2 mmcv-lite==2.1.0 mmengine ftfy regex scipy
    python bench/pytorch_baselines.py bisenetv2 [batch] [steps] [infer_reps]
    python bench/pytorch_baselines.py attanet --attanet /tmp/AttaNet [batch] [steps] [infer_reps]
    python bench/pytorch_baselines.py topformer --topformer /tmp/TopFormer [batch] [steps] [infer_reps]
    python bench/pytorch_baselines.py seaformer --seaformer /tmp/SeaFormer [batch] [steps] [infer_reps]
    python bench/pytorch_baselines.py baseg --baseg /tmp/BASeg [batch] [steps] [infer_reps]
    python bench/pytorch_baselines.py hrda --hrda /tmp/HRDA [batch] [steps] [infer_reps]
"""
import argparse
import math
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

FIXTURES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "data-fixtures")
IGNORE = 255


def bisenetv2():
    sys.path.insert(0, FIXTURES)
    from make_bisenetv2_parity import Segmentor

    model = Segmentor(23)

    def train_loss(x, y):
        main, aux = model(x)
        loss = F.cross_entropy(main, y, ignore_index=IGNORE)
        for a in aux:
            a = F.interpolate(a, size=y.shape[1:], mode="bilinear", align_corners=False)
            loss = loss + F.cross_entropy(a, y, ignore_index=IGNORE)
        return loss

    def infer(x):
        return F.interpolate(model.decode_head(model.backbone(x)), size=x.shape[2:], mode="bilinear")

    return model, train_loss, infer


def ohem(logits, y, thresh=0.7):
    """OHEM cross-entropy as AttaNet's OhemCELoss (without its .cuda())."""
    n_min = y.shape[1] * y.shape[2] // 2
    loss = F.cross_entropy(logits, y, ignore_index=IGNORE, reduction="none").view(-1)
    loss, _ = torch.sort(loss, descending=True)
    cut = -math.log(thresh)
    return loss[loss > cut].mean() if loss[n_min] > cut else loss[:n_min].mean()


def attanet(checkout):
    sys.path.insert(0, FIXTURES)
    from make_attanet_parity import inference, load_reference

    model = load_reference(checkout)(23)

    def train_loss(x, y):
        return sum(ohem(out, y) for out in model(x))

    return model, train_loss, lambda x: inference(model, x)


def topformer(checkout):
    sys.path.insert(0, FIXTURES)
    from make_topformer_parity import EncoderDecoder, load_topformer

    model = EncoderDecoder(load_topformer(checkout), 128, 23)

    def train_loss(x, y):
        return F.cross_entropy(model(x), y, ignore_index=IGNORE)

    return model, train_loss, model


def seaformer(checkout):
    sys.path.insert(0, FIXTURES)
    from make_seaformer_parity import EncoderDecoder, load

    model = EncoderDecoder(*load(checkout), "base", 23)

    def train_loss(x, y):
        return F.cross_entropy(model(x), y, ignore_index=IGNORE)

    return model, train_loss, model


def baseg(checkout):
    import cv2
    import numpy as np
    from scipy.ndimage import distance_transform_edt

    sys.path.insert(0, FIXTURES)
    from make_baseg_parity import load

    BASeg = load(checkout)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)

    def canny(self, inp, size):
        rgb = ((inp.detach()[:, :3] * std + mean) * 255).round().clamp(0, 255).to(torch.uint8)
        rgb = rgb.permute(0, 2, 3, 1).numpy()
        return torch.from_numpy(np.stack([cv2.Canny(i, 10, 100) for i in rgb])[:, None].astype(np.float32))

    BASeg.canny = canny
    model = BASeg(23, layers=101, pretrained=False)

    def boundaries(y):
        # The reference's onehot_to_binary_edges(mask_to_onehot(y, 23), 2, 23), per image.
        out = []
        for lab in y.numpy():
            pad = np.pad(np.array([lab == c for c in range(23)], dtype=np.uint8), ((0, 0), (1, 1), (1, 1)))
            edge = np.zeros(lab.shape)
            for c in range(23):
                d = (distance_transform_edt(pad[c]) + distance_transform_edt(1.0 - pad[c]))[1:-1, 1:-1]
                d[d > 2] = 0
                edge += d
            out.append((edge > 0).astype(np.float32))
        return torch.from_numpy(np.stack(out))[:, None]

    def image_weighted(logits, y):
        loss = 0.0
        for i in range(logits.shape[0]):
            hist = np.histogram(y[i].numpy().flatten(), range(24), density=True)[0]
            w = torch.tensor((hist != 0) * (1 - hist) + 1, dtype=torch.float32)
            loss = loss + F.nll_loss(F.log_softmax(logits[i : i + 1], 1), y[i : i + 1], w, ignore_index=IGNORE)
        return loss

    def bce2d(x, t):
        pos, neg = (t == 1).sum(), (t == 0).sum()
        w = torch.where(t == 1, neg / (pos + neg), torch.where(t == 0, pos / (pos + neg), 0.0))
        return F.binary_cross_entropy_with_logits(x, t, w, reduction="mean")

    def criterion(outputs, targets):
        # JointEdgeSegLoss's sum at the Cityscapes config's weights (att_weight 0).
        (seg, aux, edge), (y, boundary) = outputs, targets
        return image_weighted(seg, y) + 0.4 * F.cross_entropy(aux, y, ignore_index=IGNORE) + 160 * bce2d(edge, boundary)

    model.criterion = criterion
    cache = {}

    def train_loss(x, y):
        # The reference's own training forward, which computes the auxiliary output and calls
        # the criterion.
        if "edge" not in cache:
            cache["edge"] = boundaries(y)
        return model(x, (y, cache["edge"]))[2]

    return model, train_loss, lambda x: model(x)[0]


def hrda(checkout):
    sys.path.insert(0, FIXTURES)
    from make_hrda_parity import build, load

    hed, mit = load(checkout)
    model = build(hed, mit, "mit_b0", [32, 64, 160, 256], 23, 128, 256)

    def train_loss(x, y):
        fused, _, detail = model.decode_head.forward(model._forward_train_features(x)[0])
        y1, y2, x1, x2 = model.decode_head.hr_crop_box
        model.decode_head.reset_crop()
        fused = F.interpolate(fused, y.shape[1:], mode="bilinear", align_corners=False)
        yc = y[:, y1:y2, x1:x2]
        detail = F.interpolate(detail, yc.shape[1:], mode="bilinear", align_corners=False)
        return 0.9 * F.cross_entropy(fused, y, ignore_index=IGNORE) + 0.1 * F.cross_entropy(detail, yc, ignore_index=IGNORE)

    return model, train_loss, lambda x: model.encode_decode(x, None)


def median_seconds(fn, reps):
    """Median wall time of `reps` calls of `fn` after one warm-up call."""
    times = []
    for rep in range(reps + 1):
        t = time.perf_counter()
        fn()
        if rep > 0:
            times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("arch", choices=["bisenetv2", "attanet", "topformer", "seaformer", "baseg", "hrda"])
    p.add_argument("batch", type=int, nargs="?", default=8)
    p.add_argument("steps", type=int, nargs="?", default=5)
    p.add_argument("reps", type=int, nargs="?", default=10)
    p.add_argument("--attanet", help="a checkout of songqi-github/AttaNet")
    p.add_argument("--topformer", help="a checkout of hustvl/TopFormer")
    p.add_argument("--seaformer", help="a checkout of fudan-zvg/SeaFormer")
    p.add_argument("--baseg", help="a checkout of YangParky/BASeg at c7734f2")
    p.add_argument("--hrda", help="a checkout of lhoyer/HRDA at c370b5b")
    a = p.parse_intermixed_args()
    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    if a.arch == "attanet" and not a.attanet:
        p.error("attanet needs --attanet DIR, a checkout of songqi-github/AttaNet")
    for arch, repo in [("topformer", "hustvl/TopFormer"), ("seaformer", "fudan-zvg/SeaFormer"),
                       ("baseg", "YangParky/BASeg"), ("hrda", "lhoyer/HRDA")]:
        if a.arch == arch and not getattr(a, arch):
            p.error(f"{arch} needs --{arch} DIR, a checkout of {repo}")
    builders = {"bisenetv2": bisenetv2, "attanet": lambda: attanet(a.attanet),
                "topformer": lambda: topformer(a.topformer), "seaformer": lambda: seaformer(a.seaformer),
                "baseg": lambda: baseg(a.baseg), "hrda": lambda: hrda(a.hrda)}
    model, train_loss, infer = builders[a.arch]()
    decay = [p for n, p in model.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
    opt = torch.optim.Adam([{"params": decay, "weight_decay": 1e-4}, {"params": no_decay, "weight_decay": 0.0}], lr=3e-4)
    x = torch.randn(a.batch, 3, 128, 256)
    y = torch.randint(0, 23, (a.batch, 128, 256))

    def step():
        opt.zero_grad(set_to_none=True)
        train_loss(x, y).backward()
        opt.step()

    model.train()
    step_s = median_seconds(step, a.steps)
    model.eval()
    with torch.no_grad():
        inf_s = median_seconds(lambda: infer(x[:1]).sum().item(), a.reps)
    print(
        f"pytorch {torch.__version__}: {a.arch} batch {a.batch}: train step {step_s:.3f} s "
        f"({a.batch / step_s:.2f} images/s), inference {inf_s * 1e3:.1f} ms ({1 / inf_s:.2f} images/s)"
    )


if __name__ == "__main__":
    main()
