"""PyTorch twin of `cargo run --release -p advent-models --example bench_step`: the same
training step (train-mode forward, pixel cross-entropy, backward, Adam lr 3e-4 with weight
decay 1e-4 off BatchNorm and biases) of segmentation_models.pytorch's DeepLabV3Plus with a
ResNet-18 encoder at batch B, 3x128x256, 23 classes, and single-image inference in eval
mode, on the CPU with as many threads as cores. Median of the timed repetitions after one
warm-up. Peak memory: run it under `/usr/bin/time -f %M`.

    pip install torch segmentation-models-pytorch
    python bench/pytorch_deeplab.py [batch] [steps] [infer_reps]
"""
import os
import statistics
import sys
import time

import segmentation_models_pytorch as smp
import torch


def main():
    batch = int(sys.argv[1]) if len(sys.argv) > 1 else 8
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    reps = int(sys.argv[3]) if len(sys.argv) > 3 else 10
    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    model = smp.DeepLabV3Plus("resnet18", encoder_weights=None, in_channels=3, classes=23)
    decay = [p for n, p in model.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in model.named_parameters() if p.ndim <= 1]
    opt = torch.optim.Adam([{"params": decay, "weight_decay": 1e-4}, {"params": no_decay, "weight_decay": 0.0}], lr=3e-4)
    x = torch.randn(batch, 3, 128, 256)
    y = torch.randint(0, 23, (batch, 128, 256))
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=255)
    model.train()
    times = []
    for step in range(steps + 1):
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = loss_fn(model(x), y)
        loss.backward()
        opt.step()
        if step > 0:
            times.append(time.perf_counter() - t)
    step_s = statistics.median(times)
    model.eval()
    x1 = x[:1]
    inf = []
    with torch.no_grad():
        for rep in range(reps + 1):
            t = time.perf_counter()
            model(x1).sum().item()
            if rep > 0:
                inf.append(time.perf_counter() - t)
    inf_s = statistics.median(inf)
    print(
        f"pytorch {torch.__version__}: batch {batch}: train step {step_s:.3f} s ({batch / step_s:.2f} images/s), "
        f"inference {inf_s * 1e3:.1f} ms ({1 / inf_s:.2f} images/s)"
    )


if __name__ == "__main__":
    main()
