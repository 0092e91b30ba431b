"""Writes the MiT parity fixture of advent-models: the four stage maps of the Mix Transformer
(SegFormer's encoder) as HRDA's code builds it (lhoyer/HRDA at commit c370b5b,
`mmseg/models/backbones/mix_transformer.py`, classes `mit_b0` and `mit_b5`), on fixed inputs,
every weight set by the formula of make_deeplab_parity.py (imported from it; linear weights are
its rank-2 rule), so that no weights are committed. The Rust test is
crates/advent-models/tests/mit.rs.

HRDA is written against mmcv 1.x and mmseg 0.x, which do not install beside PyTorch 2.15. This
script therefore runs the backbone file itself, unchanged, with its framework imports
(`mmcv.runner.BaseModule`, `_load_checkpoint`, mmseg's `BACKBONES` registry and
`get_root_logger`) replaced by stand-ins; `timm.models.layers` is timm's own. Then, once, it
checks the reference against a second implementation, transformers' `SegformerModel` with
MiT-B0's config and the same weights (names mapped by hand, `kv` split into `k_proj`, `v_proj`),
and records that check's error. Run by hand, never in CI (it needs PyTorch):

    mkdir -p /tmp/HRDA && git -C <HRDA clone> archive c370b5b mmseg | tar -x -C /tmp/HRDA
    /work/venv-torch/bin/python data-fixtures/make_mit_parity.py /tmp/HRDA

It writes data-fixtures/parity/mit.safetensors:
  input         f32 (2, 3, 64, 96)  u_i (make_deeplab_parity.py) of the name "input"
  stage1..4     f64                 mit_b0's four outputs, eval mode, float64: (2, 32, 16, 24),
                                    (2, 64, 8, 12), (2, 160, 4, 6), (2, 256, 2, 3); every spatial
                                    reduction gives keys on a 2×3 grid
  odd_input     f32 (1, 9, 72, 104) u_i of the name "odd_input"
  odd_stage1..4 f64                 the reference built as mit_b0 with 9 input channels and
                                    embed_dims [8, 16, 40, 64] (our width 0.25: 8 channels per
                                    head), on odd_input: maps of 18×26, 9×13, 5×7, 3×4, whose
                                    spatial reductions drop the remainders (2×3 keys each)
and in the metadata (JSON strings): versions; state_dict and state_dict_b5 ([[name, shape], ...]
of mit_b0 and mit_b5); drop_path (the drop path rate of every block of b0 and b5, the
reference's own); counts ([{variant, in_channels, width, h, w, params, flops}]: parameters of
the backbone alone (it has no head: `self.head` is commented out in the reference), FLOPs of one
image from torch.utils.flop_counter.FlopCounterMode, run on the meta device); hf_check (the
largest difference between the reference's and transformers' stage maps in float64, with the
block and stage LayerNorms set to the reference's eps 1e-6, and with transformers' own eps 1e-5;
transformers' "sdpa" attention, which keeps float64, where its "eager" one takes the softmax in
float32).
"""

import os
import sys
import types
from functools import partial

import numpy as np
import torch
import transformers
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from make_deeplab_parity import fill_by_formula, uniform, write_fixture  # noqa: E402

OUT = os.path.join(HERE, "parity", "mit.safetensors")
COMMIT = "c370b5b0fe3c6238993435819f9a8f1518c413b5"


def load_mit(checkout: str) -> dict:
    """The reference's module namespace, its file run with stand-ins for the framework."""

    class BaseModule(nn.Module):
        def __init__(self, init_cfg=None):
            super().__init__()

    class Registry:
        def register_module(self):
            return lambda cls: cls

    runner = types.ModuleType("mmcv.runner")
    runner.BaseModule = BaseModule
    runner._load_checkpoint = None
    sys.modules["mmcv.runner"] = runner
    for name in ["mmseg", "mmseg.models", "mmseg.models.builder", "mmseg.utils"]:
        sys.modules[name] = types.ModuleType(name)
    sys.modules["mmseg.models.builder"].BACKBONES = Registry()
    sys.modules["mmseg.utils"].get_root_logger = None
    path = os.path.join(checkout, "mmseg", "models", "backbones", "mix_transformer.py")
    ns = {"__name__": "mix_transformer"}
    exec(compile(open(path).read(), path, "exec"), ns)
    return ns


def b0_kwargs(in_chans: int, embed_dims) -> dict:
    """`mit_b0`'s arguments (as its class passes them), with other input channels and widths."""
    return dict(patch_size=4, in_chans=in_chans, embed_dims=list(embed_dims), num_heads=[1, 2, 5, 8],
                mlp_ratios=[4, 4, 4, 4], qkv_bias=True, norm_layer=partial(nn.LayerNorm, eps=1e-6),
                depths=[2, 2, 2, 2], sr_ratios=[8, 4, 2, 1])


def counts(m: nn.Module, variant: str, h: int, w: int, in_chans=3, width=1.0) -> dict:
    """Parameters of `m` and FlopCounterMode's FLOPs of one (in_chans, h, w) image, run on the
    meta device (shapes only); `m` is moved there."""
    m = m.to("meta").eval()
    params = sum(p.numel() for p in m.parameters())
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(torch.zeros(1, in_chans, h, w, dtype=next(m.parameters()).dtype, device="meta"))
    return dict(variant=variant, in_channels=in_chans, width=width, h=h, w=w, params=int(params),
                flops=int(fc.get_total_flops()))


def drop_path_rates(m) -> list:
    out = []
    for s in range(1, 5):
        for blk in getattr(m, f"block{s}"):
            out.append(float(getattr(blk.drop_path, "drop_prob", 0.0)))
    return out


def hf_check(ref: nn.Module, x: torch.Tensor, outs: list) -> dict:
    """transformers' SegformerModel (MiT-B0's config) with the reference's weights: the largest
    difference of the four stage maps, with its block and stage LayerNorms at the reference's
    eps 1e-6, and at its own default."""
    from transformers import SegformerConfig, SegformerModel

    cfg = SegformerConfig(num_channels=3, num_encoder_blocks=4, depths=[2, 2, 2, 2], sr_ratios=[8, 4, 2, 1],
                          hidden_sizes=[32, 64, 160, 256], patch_sizes=[7, 3, 3, 3], strides=[4, 2, 2, 2],
                          num_attention_heads=[1, 2, 5, 8], mlp_ratios=[4, 4, 4, 4], hidden_act="gelu",
                          drop_path_rate=0.1, attn_implementation="sdpa")
    hf = SegformerModel(cfg).double().eval()
    sd = ref.state_dict()
    mapped = {}
    for s in range(4):
        r, t = f"patch_embed{s + 1}.", f"stages.{s}.patch_embeddings."
        for p in ["weight", "bias"]:
            mapped[t + "proj." + p] = sd[r + "proj." + p]
            mapped[t + "layer_norm." + p] = sd[r + "norm." + p]
            mapped[f"stages.{s}.layer_norm.{p}"] = sd[f"norm{s + 1}.{p}"]
        for j in range(2):
            r, t = f"block{s + 1}.{j}.", f"stages.{s}.blocks.{j}."
            for p in ["weight", "bias"]:
                c = sd[r + "attn.q." + p].shape[0]
                mapped[t + "layernorm_before." + p] = sd[r + "norm1." + p]
                mapped[t + "layernorm_after." + p] = sd[r + "norm2." + p]
                mapped[t + "attention.q_proj." + p] = sd[r + "attn.q." + p]
                mapped[t + "attention.k_proj." + p] = sd[r + "attn.kv." + p][:c]
                mapped[t + "attention.v_proj." + p] = sd[r + "attn.kv." + p][c:]
                mapped[t + "attention.o_proj." + p] = sd[r + "attn.proj." + p]
                if s < 3:
                    mapped[t + "attention.sequence_reduction.sequence_reduction." + p] = sd[r + "attn.sr." + p]
                    mapped[t + "attention.sequence_reduction.layer_norm." + p] = sd[r + "attn.norm." + p]
                for k in ["mlp.fc1.", "mlp.dwconv.dwconv.", "mlp.fc2."]:
                    mapped[t + k + p] = sd[r + k + p]
    assert set(mapped) == set(hf.state_dict()), set(mapped) ^ set(hf.state_dict())
    hf.load_state_dict(mapped)

    def err() -> float:
        with torch.no_grad():
            got = hf(x, output_hidden_states=True).hidden_states
        assert len(got) == 4
        return max(float((a - b).abs().max()) for a, b in zip(got, outs))

    default = err()
    for name, mod in hf.named_modules():
        if isinstance(mod, nn.LayerNorm) and ("layernorm_" in name or name.endswith(".layer_norm")) \
                and "patch_embeddings" not in name and "sequence_reduction" not in name:
            mod.eps = 1e-6
    matched = err()
    print("transformers vs reference: max abs error", matched, "(eps 1e-6),", default, "(transformers' 1e-5)")
    return {"transformers": transformers.__version__, "max_abs_err": matched, "max_abs_err_default_eps": default}


def main() -> None:
    ns = load_mit(sys.argv[1])
    torch.manual_seed(0)
    m = ns["mit_b0"]()
    names = fill_by_formula(m)
    m = m.eval().double()
    x = torch.from_numpy(uniform("input", 2 * 3 * 64 * 96).astype(np.float32).reshape(2, 3, 64, 96))
    with torch.no_grad():
        outs = m(x.double())
    tensors = {"input": x}
    tensors.update({f"stage{i + 1}": t for i, t in enumerate(outs)})

    odd = ns["MixVisionTransformer"](**b0_kwargs(9, (8, 16, 40, 64)))
    fill_by_formula(odd)
    odd = odd.eval().double()
    xo = torch.from_numpy(uniform("odd_input", 9 * 72 * 104).astype(np.float32).reshape(1, 9, 72, 104))
    with torch.no_grad():
        tensors["odd_input"] = xo
        tensors.update({f"odd_stage{i + 1}": t for i, t in enumerate(odd(xo.double()))})

    b5 = ns["mit_b5"]()
    names_b5 = [[k, list(t.shape)] for k, t in b5.state_dict().items()]
    extra = {"state_dict_b5": names_b5, "drop_path": {"b0": drop_path_rates(m), "b5": drop_path_rates(b5)},
             "hf_check": hf_check(m, x.double(), outs)}
    table = [counts(m, "b0", h, w) for h, w in [(512, 512), (512, 1024), (64, 96)]]
    table += [counts(b5, "b5", h, w) for h, w in [(512, 512), (512, 1024)]]
    table.append(counts(odd, "b0", 72, 104, in_chans=9, width=0.25))
    write_fixture(OUT, tensors, {"torch": torch.__version__, "HRDA": COMMIT}, names, table, extra)


if __name__ == "__main__":
    main()
