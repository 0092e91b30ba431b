"""PyTorch twin of `cargo run --release -p advent-models --example profile_layers`: every
layer of the list that example writes (its TSV: convs with their shapes, BatchNorm+ReLU on
each conv's output, the x4 bilinear upsampling, the loss, Adam), timed alone with PyTorch on
the CPU with as many threads as cores, forward and backward, medians of the timed
repetitions after one warm-up. Writes the same columns, with PyTorch's times.

    pip install torch segmentation-models-pytorch
    python bench/pytorch_layers.py layers-rust.tsv layers-torch.tsv [reps]
"""
import csv
import os
import statistics
import sys
import time

import segmentation_models_pytorch as smp
import torch
import torch.nn.functional as F


def timed(reps, f):
    for _ in range(3):  # warm-up: oneDNN's primitives and the thread pool
        f()
    t = []
    for _ in range(reps):
        s = time.perf_counter()
        f()
        t.append(time.perf_counter() - s)
    return statistics.median(t)


def main():
    src, dst = sys.argv[1], sys.argv[2]
    reps = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    rows = list(csv.DictReader(open(src), delimiter="\t"))
    for r in rows:
        b, cin, h, w, cout = (int(r[k]) for k in ("batch", "cin", "h", "w", "cout"))
        kind = r["kind"]
        if kind in ("BatchNorm+ReLU",):
            x = torch.randn(b, cin, h, w, requires_grad=True)
            bn = torch.nn.BatchNorm2d(cin).train()
            g = torch.randn(b, cin, h, w)
            f = lambda: F.relu(bn(x))
            fwd = timed(reps, f)
            tot = timed(reps, lambda: f().backward(g))
            bwd = max(tot - fwd, 0.0)
        elif kind == "bilinear ×4":
            x = torch.randn(b, cin, h, w, requires_grad=True)
            g = torch.randn(b, cin, 4 * h, 4 * w)
            f = lambda: F.interpolate(x, scale_factor=4, mode="bilinear", align_corners=False)
            fwd = timed(reps, f)
            bwd = max(timed(reps, lambda: f().backward(g)) - fwd, 0.0)
        elif kind == "loss":
            x = torch.randn(b, cin, h, w, requires_grad=True)
            y = torch.randint(0, cin, (b, h, w))
            f = lambda: F.cross_entropy(x, y, ignore_index=255)
            fwd = timed(reps, f)
            bwd = max(timed(reps, lambda: f().backward()) - fwd, 0.0)
        elif kind == "gemm":
            # The row's (cin, h, w) are the product's (M, K, N).
            a, bb = torch.randn(cin, h), torch.randn(h, w)
            fwd, bwd = timed(reps, lambda: a @ bb), 0.0
        elif kind == "Adam":
            model = smp.DeepLabV3Plus("resnet18", encoder_weights=None, in_channels=3, classes=23)
            decay = [p for p in model.parameters() if p.ndim > 1]
            no_decay = [p for p in model.parameters() if p.ndim <= 1]
            for p in model.parameters():
                p.grad = torch.randn_like(p)
            opt = torch.optim.Adam([{"params": decay, "weight_decay": 1e-4}, {"params": no_decay, "weight_decay": 0.0}], lr=3e-4)
            fwd, bwd = timed(reps, opt.step), 0.0
        else:
            k, s, p, d = (int(r[c]) for c in ("k", "stride", "padding", "dilation"))
            depthwise = r["depthwise"] == "1"
            x = torch.randn(b, cin, h, w, requires_grad=r["input_grad"] == "1")
            wt = torch.randn(cout, 1 if depthwise else cin, k, k, requires_grad=True)
            groups = cin if depthwise else 1
            f = lambda: F.conv2d(x, wt, None, s, p, d, groups)
            y = f()
            g = torch.randn_like(y)
            fwd = timed(reps, f)
            bwd = max(timed(reps, lambda: f().backward(g)) - fwd, 0.0)
        r["fwd_ms"], r["bwd_ms"] = f"{1e3 * fwd:.3f}", f"{1e3 * bwd:.3f}"
        print(f"{r['name']:<40} fwd {1e3 * fwd:8.2f} ms  bwd {1e3 * bwd:8.2f} ms", file=sys.stderr)
    with open(dst, "w", newline="") as out:
        wr = csv.DictWriter(out, fieldnames=list(rows[0].keys()), delimiter="\t")
        wr.writeheader()
        wr.writerows(rows)


if __name__ == "__main__":
    main()
