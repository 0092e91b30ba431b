"""Joins the layer profiles of `profile_layers` (ours) and `pytorch_layers.py` (PyTorch),
line by line, into the Markdown table of docs/BENCHMARKS.md: time by layer kind, forward
and backward, ours against PyTorch, and the convs' achieved GFLOP/s (forward FLOPs over
forward time; backward: twice those FLOPs, or once for the stem, over backward time).

    python bench/join_layers.py layers-rust.tsv layers-torch.tsv
"""
import csv
import sys
from collections import OrderedDict


def main():
    ours = list(csv.DictReader(open(sys.argv[1]), delimiter="\t"))
    theirs = list(csv.DictReader(open(sys.argv[2]), delimiter="\t"))
    assert [r["name"] for r in ours] == [r["name"] for r in theirs], "the two files list different layers"
    kinds = OrderedDict()
    for a, b in zip(ours, theirs):
        k = kinds.setdefault(a["kind"], {"n": 0, "gflop": 0.0, "bgflop": 0.0, "of": 0.0, "ob": 0.0, "tf": 0.0, "tb": 0.0})
        g = float(a["gflop"])
        k["n"] += 1
        k["gflop"] += g
        k["bgflop"] += 0.0 if a["kind"] == "gemm" else g * (2 if a["input_grad"] == "1" else 1)
        k["of"] += float(a["fwd_ms"])
        k["ob"] += float(a["bwd_ms"])
        k["tf"] += float(b["fwd_ms"])
        k["tb"] += float(b["bwd_ms"])
    print("| layer kind | n | GFLOP fwd | ours fwd ms | PyTorch fwd ms | ours bwd ms | PyTorch bwd ms | ours / PyTorch (fwd+bwd) | ours GFLOP/s fwd, bwd | PyTorch GFLOP/s fwd, bwd |")
    print("|:--|--:|--:|--:|--:|--:|--:|--:|--:|--:|")
    tot = {"of": 0.0, "ob": 0.0, "tf": 0.0, "tb": 0.0}
    for name, k in kinds.items():
        if name != "gemm":  # a yardstick, not a part of the step
            for key in tot:
                tot[key] += k[key]
        ratio = (k["of"] + k["ob"]) / max(k["tf"] + k["tb"], 1e-9)
        rate = lambda f, ms: f"{f / (ms / 1e3):.0f}" if k["gflop"] > 0 and ms > 0 else "—"
        print(
            f"| {name} | {k['n']} | {k['gflop']:.2f} | {k['of']:.1f} | {k['tf']:.1f} | {k['ob']:.1f} | {k['tb']:.1f} | {ratio:.2f} | "
            f"{rate(k['gflop'], k['of'])}, {rate(k['bgflop'], k['ob'])} | {rate(k['gflop'], k['tf'])}, {rate(k['bgflop'], k['tb'])} |"
        )
    ratio = (tot["of"] + tot["ob"]) / (tot["tf"] + tot["tb"])
    print(f"| **all** | | | **{tot['of']:.0f}** | **{tot['tf']:.0f}** | **{tot['ob']:.0f}** | **{tot['tb']:.0f}** | **{ratio:.2f}** | | |")


if __name__ == "__main__":
    main()
