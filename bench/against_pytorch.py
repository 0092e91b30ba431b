"""Side-by-side CPU benchmark: our `advent-cli bench` against PyTorch + segmentation_models.pytorch
on the same model (DeepLabV3+ ResNet-18, 23 classes), shapes (batch 8, 3x128x256) and cores,
the two programs run one after the other in alternated pairs. For each pair it prints both
programs' training step and single-image inference, the ratios of our images/s to PyTorch's
(above 1: we are faster) and both processes' peak RSS; then the median of the pair ratios.

    cargo build --release -p advent-cli
    pip install torch segmentation-models-pytorch
    python bench/against_pytorch.py [--pairs 3] [--iterations 3] [--set KEY=VALUE ...]

`--set` adds overrides to our side only (e.g. `--set train.batch_size=4` needs `--batch 4` for
PyTorch's side too). The PyTorch side is `bench/pytorch_deeplab.py`.
"""
import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run_rss(cmd):
    """Runs cmd and returns (stdout, peak RSS of that process in MB)."""
    pid = os.fork()
    if pid == 0:
        fd = os.open(tmp_out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 1)
        err = os.open(os.devnull, os.O_WRONLY)
        os.dup2(err, 2)
        os.execvp(cmd[0], cmd)
    _, status, usage = os.wait4(pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"{' '.join(cmd)} failed: rerun it by hand to see why")
    with open(tmp_out) as f:
        return f.read(), usage.ru_maxrss / 1024.0


tmp_out = os.path.join(tempfile.gettempdir(), f"against_pytorch_{os.getpid()}.out")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=3, help="timed repetitions inside each program (median)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--cli", default=os.path.join(ROOT, "target", "release", "advent-cli"))
    ap.add_argument("--set", action="append", default=[], help="extra override for our side")
    args = ap.parse_args()
    if not os.path.exists(args.cli):
        sys.exit(f"{args.cli} not found: run `cargo build --release -p advent-cli` first")
    report = os.path.join(tempfile.gettempdir(), f"against_pytorch_{os.getpid()}.json")
    ours_cmd = [args.cli, "bench", "--preset", "paper", "--set", "lsm.enabled=false", "--set", "reg.kind=none",
                "--set", f"train.batch_size={args.batch}", "--iterations", str(args.iterations), "--json", report]
    for s in args.set:
        ours_cmd += ["--set", s]
    torch_cmd = [sys.executable, os.path.join(HERE, "pytorch_deeplab.py"), str(args.batch), str(args.iterations),
                 str(max(5, args.iterations))]
    rows = []
    print(f"{'pair':>4}  {'ours step':>9}  {'torch step':>10}  {'train x':>7}  {'ours inf':>8}  {'torch inf':>9}"
          f"  {'infer x':>7}  {'ours RSS':>8}  {'torch RSS':>9}")
    for pair in range(1, args.pairs + 1):
        _, ours_rss = run_rss(ours_cmd)
        with open(report) as f:
            ours = json.load(f)
        text, torch_rss = run_rss(torch_cmd)
        m = re.search(r"train step ([0-9.]+) s .*inference ([0-9.]+) ms", text)
        if not m:
            sys.exit(f"could not read PyTorch's figures from: {text!r}")
        t_step, t_inf = float(m.group(1)), float(m.group(2)) / 1e3
        o_step, o_inf = ours["train_step_s"], ours["inference_s"]
        row = (t_step / o_step, t_inf / o_inf, ours_rss / torch_rss)
        rows.append(row)
        print(f"{pair:>4}  {o_step:>8.3f}s  {t_step:>9.3f}s  {row[0]:>7.2f}  {o_inf * 1e3:>6.1f}ms  {t_inf * 1e3:>7.1f}ms"
              f"  {row[1]:>7.2f}  {ours_rss:>6.0f}MB  {torch_rss:>7.0f}MB")
    med = [statistics.median(r[i] for r in rows) for i in range(3)]
    print(f"median of {len(rows)} pairs: training {med[0]:.2f}x PyTorch's images/s, inference {med[1]:.2f}x its "
          f"frames/s, peak RSS {med[2]:.2f}x its")
    for path in (report, tmp_out):
        if os.path.exists(path):
            os.remove(path)


if __name__ == "__main__":
    main()
