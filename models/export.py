#!/usr/bin/env python3
"""Export a VCoT-Grasp checkpoint to a graspd MODEL PACKAGE (TorchScript pieces + manifest).

Package interface (what the Rust runtime is written against; all boundaries float32 / int64):

  encode_images.pt  forward(pixel_values f32[N,3,224,224]) -> f32[N,256,D]
                    = projector(siglip(x).last_hidden_state) / sqrt(D): the rows for `<image>` slots.
  embed_tokens.pt   forward(ids i64[1,T]) -> f32[1,T,D], raw embedding rows, NOT x sqrt(D).
  decoder.pt        forward(inputs_embeds f32[1,T,D] (unscaled; x sqrt(D) inside), position_ids i64[1,T],
                            attn_bias f32[1,1,T,P+T] (0 visible, large negative blocked),
                            past_k f32[NL,1,Hkv,P,hd], past_v f32[NL,1,Hkv,P,hd])
                    -> (logits f32[1,V] at the last position after the final soft-cap,
                        k f32[NL,1,Hkv,P+T,hd], v f32[NL,1,Hkv,P+T,hd]).  Prefill: P=0. Steps: T=1.
                    MLP head only, a second method over the same weights:
                    grasp(inputs_embeds f32[1,L,D], position_ids i64[1,L],
                          attn_bias f32[1,1,L,L], action_index i64[A]) -> f32[A]
                    (final-norm hidden states at those positions -> action head; no LM head).
  tokenizer.json    copied from the checkpoint.
  manifest.json     dims, token ids, mask convention, soft-caps, dtype, quantization, source hash.

The modules are torch.jit.trace'd wrappers that call transformers' own Gemma2/SigLIP submodules, so
the arithmetic is HF's; only the layer loop (with an explicit stacked KV cache) is ours, and
`--verify` (on by default) checks it against reference.py's HF forward on one query.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import warnings
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference import (  # noqa: E402
    MASK_MODES, HFRunner, QueryResult, run_query, attn_bias,
)
from transformers.models.gemma2.modeling_gemma2 import apply_rotary_pos_emb, eager_attention_forward  # noqa: E402
from vcot_common import (  # noqa: E402
    ANGLE_BINS, IMAGE_MEAN, IMAGE_SIZE, IMAGE_STD, NUM_ACTION_TOKENS, NUM_IMAGE_TOKENS, WORKING_SIZE,
    TokenIds, VCoTModel, checkpoint_sha256, dtype_from_name, load_checkpoint, log,
)

FORMAT_VERSION = 1
warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", message=".*quantize_per_tensor.*")
warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)


class EncodeImages(nn.Module):
    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        self.vision, self.projector, self.dtype = m.vision, m.projector, m.dtype
        self.sqrt_d = m.hidden_size ** 0.5

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        feats = self.vision(pixel_values.to(self.dtype)).last_hidden_state
        return (self.projector(feats) / self.sqrt_d).float()  # same op as the reference (§6.2 step 2)


class EmbedTokens(nn.Module):
    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        self.weight = m.lm.model.embed_tokens.weight

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        return nn.functional.embedding(ids, self.weight).float()


class _Layers(nn.Module):
    """Gemma2 decoder layers as HF runs them (eager attention), with an explicit stacked KV cache."""

    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        lm = m.lm.model
        self.layers, self.norm, self.rotary = lm.layers, lm.norm, lm.rotary_emb
        self.dtype = m.dtype
        self.register_buffer("normalizer", m.normalizer(), persistent=False)
        self.softcap = m.attn_softcap
        self.head_dim = m.lm.config.head_dim

    def run(self, embeds: torch.Tensor, position_ids: torch.Tensor, bias: torch.Tensor,
            past_k: torch.Tensor | None, past_v: torch.Tensor | None):
        h = embeds.to(self.dtype) * self.normalizer
        bias = bias.to(self.dtype)
        cos, sin = self.rotary(h, position_ids)
        ks, vs = [], []
        for i, layer in enumerate(self.layers):
            attn = layer.self_attn
            residual = h
            x = layer.input_layernorm(h)
            shape = (x.shape[0], x.shape[1], -1, self.head_dim)
            q = attn.q_proj(x).view(shape).transpose(1, 2)
            k = attn.k_proj(x).view(shape).transpose(1, 2)
            v = attn.v_proj(x).view(shape).transpose(1, 2)
            q, k = apply_rotary_pos_emb(q, k, cos, sin)
            if past_k is not None:
                k = torch.cat([past_k[i].to(self.dtype), k], dim=2)
                v = torch.cat([past_v[i].to(self.dtype), v], dim=2)
            ks.append(k)
            vs.append(v)
            o, _ = eager_attention_forward(attn, q, k, v, bias, dropout=0.0, scaling=attn.scaling,
                                           softcap=self.softcap)
            o = attn.o_proj(o.reshape(x.shape[0], x.shape[1], -1))
            h = residual + layer.post_attention_layernorm(o)
            residual = h
            h = residual + layer.post_feedforward_layernorm(layer.mlp(layer.pre_feedforward_layernorm(h)))
        return h, ks, vs


class Decoder(nn.Module):
    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        self.core = _Layers(m)
        self.lm_head = m.lm.lm_head
        self.final_softcap = m.final_softcap

    def forward(self, inputs_embeds, position_ids, attn_bias, past_k, past_v):
        h, ks, vs = self.core.run(inputs_embeds, position_ids, attn_bias, past_k, past_v)
        logits = self.lm_head(self.core.norm(h[:, -1]))  # like logits_to_keep=1
        if self.final_softcap is not None:
            logits = torch.tanh(logits / self.final_softcap) * self.final_softcap
        return logits.float(), torch.stack(ks).float(), torch.stack(vs).float()


class Grasp(nn.Module):
    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        self.core = _Layers(m)
        self.head = m.action_head

    def forward(self, inputs_embeds, position_ids, attn_bias, action_index):
        h, _, _ = self.core.run(inputs_embeds, position_ids, attn_bias, None, None)
        # RMSNorm is per position, so normalising only the A selected rows equals HF's full norm.
        picked = self.core.norm(h[0].index_select(0, action_index))
        return self.head(picked).float()


class DecoderWithGrasp(nn.Module):
    """decoder.pt for MLP-head packages: `forward` is the decoder, and a second method `grasp`
    (the `Grasp` wrapper's forward) runs turn 2 into the action head over the SAME weight tensors
    (TorchScript stores shared tensors once; the runtime calls it with `method_is("grasp", ..)`).
    """

    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        self.decoder = Decoder(m)
        self.action = Grasp(m)

    def forward(self, inputs_embeds, position_ids, attn_bias, past_k, past_v):
        return self.decoder(inputs_embeds, position_ids, attn_bias, past_k, past_v)

    def grasp(self, inputs_embeds, position_ids, attn_bias, action_index):
        return self.action(inputs_embeds, position_ids, attn_bias, action_index)


# --- Driving a package (the Rust runtime's algorithm, in Python) --------------------------------
class TorchScriptRunner:
    """Runs a model package exactly through its TorchScript interface (mirror of the Rust runtime)."""

    def __init__(self, pkg: Path) -> None:
        from tokenizers import Tokenizer

        self.manifest = json.loads((pkg / "manifest.json").read_text())
        mf = self.manifest
        files = mf["files"]
        self.encode = torch.jit.load(str(pkg / files["encode_images"]))
        self.embed = torch.jit.load(str(pkg / files["embed_tokens"]))
        self.decoder = torch.jit.load(str(pkg / files["decoder"]))
        self.tokenizer = Tokenizer.from_file(str(pkg / files["tokenizer"]))
        t = mf["token_ids"]
        self.ids = TokenIds(t["pad"], t["eos"], t["bos"], t["newline"], t["image"], t["action"], t["loc0"], t["loc_count"])
        self.head, self.mask = mf["head"], mf["mask"]
        self.shape = (mf["num_layers"], 1, mf["num_kv_heads"], 0, mf["head_dim"])

    @torch.no_grad()
    def encode_images(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.encode(pixel_values)

    def _embeds(self, ids: list[int], feats: torch.Tensor) -> torch.Tensor:
        t = torch.tensor([ids])
        e = self.embed(t)
        slots = (t[0] == self.ids.image).nonzero().squeeze(1)
        e[0, slots] = feats.reshape(-1, feats.shape[-1])
        return e

    @torch.no_grad()
    def greedy(self, ids: list[int], feats: torch.Tensor, n_new: int):
        L = len(ids)
        e = self._embeds(ids, feats)
        pos = torch.arange(1, L + 1)[None]
        bias = attn_bias(L, 0, L, self.mask, torch.float32)
        pk = pv = torch.zeros(self.shape)
        out, logits_all = [], []
        for step in range(n_new):
            logits, pk, pv = self.decoder(e, pos, bias, pk, pv)
            nxt = int(torch.argmax(logits[0]))
            out.append(nxt)
            logits_all.append(logits[0])
            if nxt == self.ids.eos:
                break
            P = L + step
            e = self.embed(torch.tensor([[nxt]]))
            pos = torch.tensor([[P + 1]])
            bias = attn_bias(1, P, L, self.mask, torch.float32)
        return out, logits_all

    @torch.no_grad()
    def actions(self, ids: list[int], feats: torch.Tensor) -> torch.Tensor:
        L = len(ids)
        where = (torch.tensor(ids) == self.ids.action).nonzero().squeeze(1)
        args = (self._embeds(ids, feats), torch.arange(1, L + 1)[None], attn_bias(L, 0, L, self.mask, torch.float32), where)
        return self.decoder.grasp(*args)


# --- Export --------------------------------------------------------------------------------------
def prepare_model(ckpt: Path, dtype_name: str, head: str | None, attn_softcap: float | None,
                  quantize: str | None, progress: bool = False) -> VCoTModel:
    """Load the checkpoint and, for int8, apply torch.ao dynamic quantization to every nn.Linear
    (vision, projector, decoder, LM head, action head). The embedding table stays float: it is a
    lookup, and the real 257216-row table is handled by dtype, not by quantization."""
    m = load_checkpoint(ckpt, dtype_from_name(dtype_name), head, attn_softcap, progress=progress)
    if quantize:
        from torch.ao.quantization import quantize_dynamic

        for name in ("vision", "projector", "lm", "action_head"):
            mod = getattr(m, name)
            if mod is None:
                continue
            if progress:
                log(f"[int8] dynamic quantization of nn.Linear in {name}")
            setattr(m, name, quantize_dynamic(mod, {nn.Linear}, dtype=torch.qint8, inplace=False))
    return m


def _trace(name: str, module: nn.Module, example: tuple | dict[str, tuple], out: Path, device: str) -> str:
    """Trace `module` (one example tuple, or {method: example} for several methods) and save it."""
    t = time.perf_counter()
    log(f"[{name}] tracing ...")
    module.to(device)  # wrapper-level buffers (the sqrt(D) normaliser) too
    with torch.no_grad():
        if isinstance(example, dict):
            traced = torch.jit.trace_module(module, example, check_trace=False)
        else:
            traced = torch.jit.trace(module, example, check_trace=False)
    fname = f"{name}.pt"
    traced.save(str(out / fname))
    log(f"[{name}] saved {fname} ({(out / fname).stat().st_size / 1e6:.1f} MB, {time.perf_counter() - t:.1f} s)")
    return fname


def export(ckpt: Path, out: Path, dtype_name: str = "fp32", quantize: str | None = None, device: str = "cpu",
           head: str | None = None, mask: str = "prefix_bidirectional", attn_softcap: float | None = None) -> dict:
    if quantize and dtype_name != "fp32":
        raise SystemExit("--quantize int8 works on fp32 weights (torch.ao dynamic quantization); use --dtype fp32")
    if quantize and device != "cpu":
        raise SystemExit("--quantize int8 is CPU-only (torch.ao dynamic quantized Linear has no CUDA kernel)")
    if mask not in MASK_MODES:
        raise SystemExit(f"--mask must be one of {MASK_MODES}")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    log(f"[load] {ckpt} as {dtype_name}")
    m = prepare_model(ckpt, dtype_name, head, attn_softcap, quantize, progress=True)
    tc = m.lm.config
    log(f"[load] head={m.head} D={tc.hidden_size} layers={tc.num_hidden_layers} vocab={tc.vocab_size} "
        f"tied_head={m.tied_head} ({time.perf_counter() - t0:.1f} s)")
    for mod in (m.vision, m.projector, m.lm, m.action_head):
        if mod is not None:
            mod.to(device)

    D, NL, Hkv, hd = tc.hidden_size, tc.num_hidden_layers, tc.num_key_value_heads, tc.head_dim
    dev = torch.device(device)
    files: dict[str, str] = {}
    files["encode_images"] = _trace("encode_images", EncodeImages(m), (torch.randn(1, 3, IMAGE_SIZE, IMAGE_SIZE, device=dev),), out, device)
    files["embed_tokens"] = _trace("embed_tokens", EmbedTokens(m), (torch.tensor([[m.ids.bos, m.ids.newline, m.ids.image]], device=dev),), out, device)
    # Trace with P>0 and T>1 so neither dimension is specialised (both generalise: prefill P=0, step T=1).
    P, T = 5, 3
    ex = (torch.randn(1, T, D, device=dev) * D ** -0.5, torch.arange(P + 1, P + T + 1, device=dev)[None],
          torch.zeros(1, 1, T, P + T, device=dev), torch.randn(NL, 1, Hkv, P, hd, device=dev),
          torch.randn(NL, 1, Hkv, P, hd, device=dev))
    log(f"[decoder] {NL} layers")
    if m.head == "mlp":
        L = 7
        ex_g = (torch.randn(1, L, D, device=dev) * D ** -0.5, torch.arange(1, L + 1, device=dev)[None],
                torch.zeros(1, 1, L, L, device=dev), torch.tensor([2, 3, 5], device=dev))
        # One module, two methods over the same weights: a separate grasp.pt would hold a
        # second copy of every decoder layer (about 5 GB for the released 3B model).
        files["decoder"] = _trace("decoder", DecoderWithGrasp(m), {"forward": ex, "grasp": ex_g}, out, device)
    else:
        files["decoder"] = _trace("decoder", Decoder(m), ex, out, device)
    shutil.copyfile(ckpt / "tokenizer.json", out / "tokenizer.json")
    files["tokenizer"] = "tokenizer.json"
    log("[hash] source checkpoint sha256")
    manifest = {
        "format_version": FORMAT_VERSION,
        "head": m.head,
        "hidden_size": D,
        "vocab_size": tc.vocab_size,
        "num_layers": NL,
        "num_kv_heads": Hkv,
        "head_dim": hd,
        "image_tokens": NUM_IMAGE_TOKENS,
        "image_size": IMAGE_SIZE,
        "working_size": WORKING_SIZE,
        "num_action_tokens": NUM_ACTION_TOKENS,
        "angle_bins": ANGLE_BINS,
        "token_ids": m.ids.as_manifest(),
        "mask": mask,
        "attn_softcap": attn_softcap,
        "final_softcap": m.final_softcap,
        "dtype": dtype_name,
        "quantization": "dynamic_int8" if quantize else None,
        "image_mean": list(IMAGE_MEAN),
        "image_std": list(IMAGE_STD),
        "source_checkpoint_sha256": checkpoint_sha256(ckpt),
        "files": files,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    log(f"[done] {out} in {time.perf_counter() - t0:.1f} s")
    return manifest


def compare(ref: QueryResult, got: QueryResult) -> dict:
    """Token-for-token and float comparison of two query results (reference vs package)."""
    def maxdiff(a: str) -> float | None:
        x, y = ref.tensors.get(a), got.tensors.get(a)
        if x is None or y is None or x.shape != y.shape:
            return None
        return float((x.float() - y.float()).abs().max())

    rep = {
        "turn1_ids_equal": ref.detect_token_ids == got.detect_token_ids,
        "box_equal": ref.bbox_px == got.bbox_px,
        "crop_equal": ref.crop_px == got.crop_px,
        "grasp_equal": ref.grasp == got.grasp,
        "ok_equal": ref.ok == got.ok,
    }
    if ref.head == "lm":
        rep["turn2_ids_equal"] = ref.grasp_token_ids == got.grasp_token_ids
    for name in ("image_features_w", "image_features_crop", "turn1_step_logits", "turn2_step_logits", "actions"):
        d = maxdiff(name)
        if d is not None:
            rep[f"max_abs_diff_{name}"] = d
    return rep


def verify(ckpt: Path, pkg: Path, image: Path, obj: str, dtype_name: str, head: str | None, mask: str,
           attn_softcap: float | None, quantize: str | None = None) -> dict:
    """Reload the package's TorchScript modules and compare one query with the HF reference.

    For an int8 package the reference runs HF's forward on the same dynamically quantized modules,
    so this checks the export itself; the int8-vs-fp32 difference is a separate question.
    """
    model = prepare_model(ckpt, dtype_name, head, attn_softcap, quantize)
    ref = run_query(HFRunner(model, mask), image, obj)
    got = run_query(TorchScriptRunner(pkg), image, obj)
    rep = compare(ref, got)
    log("[verify] " + json.dumps(rep))
    return rep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32")
    ap.add_argument("--quantize", choices=["int8"])
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--head", choices=["mlp", "lm"])
    ap.add_argument("--mask", choices=MASK_MODES, default="prefix_bidirectional",
                    help="recorded in the manifest; the runtime builds attn_bias accordingly (spec §6.4)")
    ap.add_argument("--attn-softcap", type=float, default=None,
                    help="bake in Gemma2's attention soft-cap (e.g. 50); default off like the reference eval")
    ap.add_argument("--verify-image", type=Path, help="image for the post-export parity check")
    ap.add_argument("--verify-object", default="cup")
    ap.add_argument("--no-verify", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    export(args.checkpoint, args.out, args.dtype, args.quantize, args.device, args.head, args.mask, args.attn_softcap)
    if args.no_verify:
        return
    if args.device != "cpu":
        log("[verify] skipped: the Python parity check runs on CPU packages")
        return
    image = args.verify_image
    if image is None:
        from make_scene import tabletop_scene

        import tempfile

        image = Path(tempfile.mkdtemp()) / "verify_scene.png"  # not inside the package
        tabletop_scene(seed=0).save(image)
    rep = verify(args.checkpoint, args.out, image, args.verify_object, args.dtype, args.head, args.mask,
                 args.attn_softcap, args.quantize)
    if not all(v for k, v in rep.items() if k.endswith("_equal")):
        sys.exit("[verify] PARITY FAILURE: the package does not reproduce the reference (see above)")


if __name__ == "__main__":
    main()
