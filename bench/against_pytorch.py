"""Side-by-side CPU benchmark: our `advent-cli bench` against PyTorch + segmentation_models.pytorch
on the same model (DeepLabV3+ ResNet-18, 23 classes), shapes (batch 8, 3x128x256) and cores,
the two programs run one after the other in alternated pairs. For each pair it prints both
programs' training step and single-image inference, the ratios of our images/s to PyTorch's
(above 1: we are faster) and both processes' peak RSS; then the median of the pair ratios.

    cargo build --release -p advent-cli
    pip install torch segmentation-models-pytorch
    python bench/against_pytorch.py [--pairs 3] [--iterations 3] [--set KEY=VALUE ...] [--simd LEVEL ...]

`--set` adds overrides to our side only (e.g. `--set train.batch_size=4` needs `--batch 4` for
PyTorch's side too). The PyTorch side is `bench/pytorch_deeplab.py`.

`--simd LEVEL` (repeatable: `best`, `portable`, `avx2`, `avx512`) runs our side once per level
in each pair, the levels taking turns at going first, with `ADVENT_SIMD` holding our kernels
to it (`best`: unset, an inherited one dropped; gemm's products pick their own extension
either way), each against the pair's one PyTorch run; it prints each level's medians and,
from the second level on, the median and range over the pairs of its images/s and frames/s
over the first level's in the same pair. On an AVX-512 machine, `--simd best --simd avx2`
measures how far the AVX2 path is from the AVX-512 one. A level the machine lacks (the smoke
preset's report, run first, does not confirm it) stops the script.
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


def run_rss(cmd, env=None):
    """Runs cmd (in env, else ours) and returns (stdout, peak RSS of that process in MB)."""
    pid = os.fork()
    if pid == 0:
        fd = os.open(tmp_out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 1)
        err = os.open(os.devnull, os.O_WRONLY)
        os.dup2(err, 2)
        os.execvpe(cmd[0], cmd, os.environ if env is None else env)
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
    ap.add_argument("--simd", action="append", choices=["best", "portable", "avx2", "avx512"],
                    help="a level for our kernels (repeatable; default: best)")
    args = ap.parse_args()
    levels = list(dict.fromkeys(args.simd or ["best"]))
    if not os.path.exists(args.cli):
        sys.exit(f"{args.cli} not found: run `cargo build --release -p advent-cli` first")
    report = os.path.join(tempfile.gettempdir(), f"against_pytorch_{os.getpid()}.json")
    try:
        compare(args, levels, report)
    finally:
        for path in (report, tmp_out):
            if os.path.exists(path):
                os.remove(path)


def env_for(level):
    """Our environment with ADVENT_SIMD holding our kernels to `level` (`best`: none, an
    inherited one dropped)."""
    env = {k: v for k, v in os.environ.items() if k != "ADVENT_SIMD"}
    if level != "best":
        env["ADVENT_SIMD"] = level
    return env


def spread(values):
    """`median (smallest-largest)` of ratios."""
    return f"{statistics.median(values):.2f}x ({min(values):.2f}-{max(values):.2f})"


def compare(args, levels, report):
    # A forced level the machine lacks falls back to the best one, which the report would
    # say: find out on the smoke preset before the long runs.
    for level in levels:
        if level == "best":
            continue
        run_rss([args.cli, "bench", "--preset", "smoke", "--iterations", "1", "--json", report], env_for(level))
        with open(report) as f:
            ran = json.load(f).get("simd")
        if ran != level:
            sys.exit(f"asked for our kernels at {level}, the report says they ran at {ran}: this machine "
                     "lacks it (or the binary is older than the report's `simd` field)")
    ours_cmd = [args.cli, "bench", "--preset", "paper", "--set", "lsm.enabled=false", "--set", "reg.kind=none",
                "--set", f"train.batch_size={args.batch}", "--iterations", str(args.iterations), "--json", report]
    for s in args.set:
        ours_cmd += ["--set", s]
    torch_cmd = [sys.executable, os.path.join(HERE, "pytorch_deeplab.py"), str(args.batch), str(args.iterations),
                 str(max(5, args.iterations))]
    rows = {level: [] for level in levels}
    # Per pair, each level's images/s and frames/s over the first level's.
    against_first = {level: [] for level in levels[1:]}
    print(f"{'pair':>4}  {'simd':>13}  {'ours step':>9}  {'torch step':>10}  {'train x':>7}  {'ours inf':>8}"
          f"  {'torch inf':>9}  {'infer x':>7}  {'ours RSS':>8}  {'torch RSS':>9}")
    for pair in range(1, args.pairs + 1):
        # The levels take turns at running first, so that none always follows another.
        k = (pair - 1) % len(levels)
        ours = {}
        for level in levels[k:] + levels[:k]:
            _, rss = run_rss(ours_cmd, env_for(level))
            with open(report) as f:
                ours[level] = (json.load(f), rss)
        text, torch_rss = run_rss(torch_cmd)
        m = re.search(r"train step ([0-9.]+) s .*inference ([0-9.]+) ms", text)
        if not m:
            sys.exit(f"could not read PyTorch's figures from: {text!r}")
        t_step, t_inf = float(m.group(1)), float(m.group(2)) / 1e3
        for level in levels:
            got, ours_rss = ours[level]
            o_step, o_inf = got["train_step_s"], got["inference_s"]
            row = (t_step / o_step, t_inf / o_inf, ours_rss / torch_rss)
            rows[level].append(row)
            if level != levels[0]:
                base = ours[levels[0]][0]
                against_first[level].append((base["train_step_s"] / o_step, base["inference_s"] / o_inf))
            ran = got.get("simd") or "?"
            label = ran if level == ran else f"{level}->{ran}"
            print(f"{pair:>4}  {label:>13}  {o_step:>8.3f}s  {t_step:>9.3f}s  {row[0]:>7.2f}  {o_inf * 1e3:>6.1f}ms"
                  f"  {t_inf * 1e3:>7.1f}ms  {row[1]:>7.2f}  {ours_rss:>6.0f}MB  {torch_rss:>7.0f}MB")
    for level in levels:
        med = [statistics.median(r[i] for r in rows[level]) for i in range(3)]
        print(f"{level}: median of {args.pairs} pairs: training {med[0]:.2f}x PyTorch's images/s, inference "
              f"{med[1]:.2f}x its frames/s, peak RSS {med[2]:.2f}x its")
    for level, pairs in against_first.items():
        print(f"{level} against {levels[0]}, per pair (median, range): training {spread([p[0] for p in pairs])} "
              f"the images/s, inference {spread([p[1] for p in pairs])} the frames/s")

if __name__ == "__main__":
    main()
