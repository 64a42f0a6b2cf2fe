#!/usr/bin/env python3
"""Export a VCoT-Grasp checkpoint to a graspd MODEL PACKAGE (TorchScript pieces + manifest).

Package interface (what the Rust runtime is written against; all boundaries float32 / int64):

  encode_images.pt  forward(pixel_values f32[N,3,224,224]) -> f32[N,256,D]
                    = projector(siglip(x).last_hidden_state) / sqrt(D): the rows for `<image>` slots.
  embed_tokens.pt   forward(ids i64[1,T]) -> f32[1,T,D], raw embedding rows, NOT x sqrt(D).
                    int8 packages: forward(ids i64[1,T], rows i8[V,D]) -> the same, the rows being
  embed_rows.i8     the table's int8 rows, raw (V x D bytes, row-major), which the runtime maps
                    from the file (only the rows a prompt reads become resident; the per-row scales
                    are inside embed_tokens.pt).
  decoder.pt        forward(inputs_embeds f32[1,T,D] (unscaled; x sqrt(D) inside), position_ids i64[1,T],
                            attn_bias f32[1,1,T,P+T] (0 visible, large negative blocked),
                            past_k f32[NL,1,Hkv,P,hd], past_v f32[NL,1,Hkv,P,hd])
                    -> (logits f32[1,V] at the last position after the final soft-cap,
                        k f32[NL,1,Hkv,P+T,hd], v f32[NL,1,Hkv,P+T,hd]).  Prefill: P=0. Steps: T=1.
                    next_token(same inputs) -> (i64[2] = (greedy token, or -1 if non-finite;
                        candidate rows), k, v): what the runtime calls. fp32 heads are screened by an int8
                        copy with a rigorous error bound, then rescored exactly (ScreenedGreedyHead).
                    MLP head only, a second method over the same weights:
                    grasp(inputs_embeds f32[1,L,D], position_ids i64[1,L],
                          attn_bias f32[1,1,L,L], action_index i64[A]) -> f32[A]
                    (final-norm hidden states at those positions -> action head; no LM head).
                    next_token_visible(inputs_embeds, position_ids, past_k, past_v) and
                    grasp_visible(inputs_embeds, position_ids, action_index): the same with no bias,
                    for calls where every query sees every key (decode steps; prefix-bidirectional
                    prompts), bit-identical to an all-zero bias and faster.
  tokenizer.json    copied from the checkpoint.
  manifest.json     dims, token ids, mask convention, soft-caps, dtype, quantization, source hash.

The modules are torch.jit.trace'd wrappers that call transformers' own Gemma2/SigLIP submodules, so
the arithmetic is HF's. The tanh-GELU, the RMSNorms and the rotary step go through graspd's own
operators (graspd::gelu_tanh, rms_norm, rope; `custom_ops` in the manifest): ATen's arithmetic in
Python, graspd's kernels in the runtime. Only the layer loop (with an explicit stacked KV cache) is
ours, and `--verify` (on by default) checks it against reference.py's HF forward on one query;
below fp32 its SDPA call too (`_sdpa_like_hf`: HF's query-length-dependent shaping, at run time).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import multiprocessing
import os
import resource
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Optional

import torch
import torch.nn as nn
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.models.gemma2.modeling_gemma2 import eager_attention_forward, repeat_kv

from .common import (
    ANGLE_BINS, IMAGE_MEAN, IMAGE_SIZE, IMAGE_STD, MASK_MODES, NUM_ACTION_TOKENS, NUM_IMAGE_TOKENS, WORKING_SIZE,
    ATTENTION_MODES, ROPE_OP, GraspdGeluTanh, GraspdRMSNorm, VCoTModel, checkpoint_sha256, dtype_from_name,
    load_checkpoint, log, resolve_attention, resolve_quant_engine, set_quant_engine,
)
from .reference import HFRunner, QueryResult, run_query
from .runner import MANIFEST, TorchScriptRunner

UNVERIFIED_MANIFEST = "manifest.unverified.json"  # until the parity check has passed
FORMAT_VERSION = 3  # 2: decoder.next_token (exact greedy token without full fp32 logits); 3: custom_ops
warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", message=".*quantize_per_tensor.*")
warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)


class EncodeImages(nn.Module):
    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        self.vision, self.projector, self.dtype = m.vision, m.projector, m.dtype  # attention: m's config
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


def int8_rows(w: torch.Tensor, chunk: int = 16384) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric int8 per row: (q i8[V,D], scale f32[V]) with q * scale the row, rounded. Chunked:
    the 3B table has 593 M entries."""
    V = w.shape[0]
    q, scale = torch.empty(w.shape, dtype=torch.int8), torch.empty(V)
    for i in range(0, V, chunk):
        rows = w[i:i + chunk].detach().float()
        sc = rows.abs().amax(1) / 127.0
        sc = torch.where(sc > 0, sc, torch.ones_like(sc))  # an all-zero row: q = 0
        scale[i:i + chunk] = sc
        q[i:i + chunk] = torch.round(rows / sc[:, None]).clamp(-127, 127).to(torch.int8)
    return q, scale


def round_embedding_to_int8_rows(m: VCoTModel) -> None:
    """int8 packages keep the token embedding as int8 rows (EmbedTokensInt8): the reference then
    runs on the same table, dequantized in place (q * scale in f32, as the package computes it),
    so the parity check still compares like with like. The rows are kept on the embedding module
    for the export (quantizing the rounded table again could move a scale by one ulp)."""
    emb = m.lm.model.embed_tokens
    q, scale = int8_rows(emb.weight)
    chunk = 16384
    with torch.no_grad():
        for i in range(0, q.shape[0], chunk):
            emb.weight[i:i + chunk] = q[i:i + chunk].float() * scale[i:i + chunk, None]
    emb.graspd_int8_rows = (q, scale)


class EmbedTokensInt8(nn.Module):
    """The int8 package's embedding: int8 rows and one f32 scale per row, a quarter of the fp32
    table's bytes (the released model's 257216 x 2304 table: 0.59 GB against 2.37). The rows are
    not inside the module but an input, `embed_rows.i8` mapped from the file by the runtime: a
    lookup reads a handful of rows, so only those pages become resident (0.55 GiB of the 3B
    package's 3.4 that a TorchScript constant would hold in memory). Its values are those of
    round_embedding_to_int8_rows, bit for bit."""

    def __init__(self, m: VCoTModel) -> None:
        super().__init__()
        _, scale = m.lm.model.embed_tokens.graspd_int8_rows  # prepare_model's (int8)
        self.register_buffer("scale", scale)

    def forward(self, ids: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        flat = ids.reshape(-1)
        out = rows.index_select(0, flat).float() * self.scale.index_select(0, flat)[:, None]
        return out.reshape(ids.shape[0], ids.shape[1], -1)


EMBED_ROWS = "embed_rows.i8"


def write_embed_rows(m: VCoTModel, out: Path) -> str:
    """The int8 rows as the raw file EmbedTokensInt8 takes (`files.embed_rows`)."""
    q, _ = m.lm.model.embed_tokens.graspd_int8_rows
    q.contiguous().numpy().tofile(out / EMBED_ROWS)
    return EMBED_ROWS


def _rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """HF's apply_rotary_pos_emb for one tensor as graspd::rope (ATen's ops in Python; one pass,
    bit-identical, in the runtime)."""
    return torch.ops.graspd.rope(x, cos, sin)


def _sdpa_like_hf(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: Optional[torch.Tensor], scaling: float,
                  n_rep: int) -> torch.Tensor:
    """transformers' sdpa_attention_forward (5.x) as the reference's forward calls it, with the
    choice that depends on the query length made at run time (TorchScript `if`): a trace would
    freeze the branch of its example's length, T=3, into every call.

    HF passes a mask at every step (attn_bias), and for ONE query with grouped KV heads
    (n_rep > 1) it packs the query (`pack_gqa`: [B, H, 1, hd] -> [B, Hkv, n_rep, hd]), so SDPA
    sees n_rep query rows per KV head rather than one row per head. The CPU flash-attention
    kernel rounds those two shapes differently: in bf16 one call in ~20 (8 heads over 4 KV heads
    of 256, the 3B's) to one in 3-5 (16 over 4) comes out a bf16 step apart somewhere (in fp32
    every call, by up to ~5e-6), which over 26 layers and 4 decode steps changed the 3B bf16
    package's tokens. So T == 1 is packed here too, with or without a bias (an all-zero bias adds
    +0.0 to each score: the same values, checked). T > 1: repeat_kv with a bias, SDPA's own GQA
    without one, as HF does (the two are bit-identical to each other)."""
    T = q.size(2)
    if n_rep > 1 and T == 1:
        qp = q.reshape(q.size(0), q.size(1) // n_rep, n_rep, q.size(3))
        o = nn.functional.scaled_dot_product_attention(qp, k, v, attn_mask=bias, dropout_p=0.0, is_causal=False,
                                                       scale=scaling)
    elif n_rep > 1 and bias is None and k.size(-1) == v.size(-1) and v.size(-1) <= 256:  # HF's use_gqa_in_sdpa
        o = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=None, dropout_p=0.0, is_causal=False,
                                                       scale=scaling, enable_gqa=True)
    else:
        if n_rep > 1:
            k, v = repeat_kv(k, n_rep), repeat_kv(v, n_rep)
        o = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=bias, dropout_p=0.0, is_causal=False,
                                                       scale=scaling)
    return o.reshape(o.size(0), -1, T, v.size(-1)).transpose(1, 2).contiguous()


class _Layers(nn.Module):
    """Gemma2 decoder layers as HF runs them (eager attention), with an explicit stacked KV cache."""

    def __init__(self, m: VCoTModel, attention: str) -> None:
        super().__init__()
        lm = m.lm.model
        # sdpa: HF's own SDPA path, the kernel the released model's inference runs (docs/spec/vcot-inference.md §6.4);
        # it has no attention soft-cap, so a baked-in soft-cap needs eager.
        self.attention = eager_attention_forward if attention == "eager" else sdpa_attention_forward
        self.layers, self.norm, self.rotary = lm.layers, lm.norm, lm.rotary_emb
        self.dtype = m.dtype
        self.register_buffer("normalizer", m.normalizer(), persistent=False)
        self.softcap = m.attn_softcap
        self.head_dim = m.lm.config.head_dim
        # Below fp32, SDPA's rounding depends on how HF shapes a one-query step (_sdpa_like_hf), so
        # that shaping is followed at run time. fp32 (and int8) packages keep the traced call: their
        # arithmetic is as it was, bit for bit (within fp32 rounding of HF's, and token-exact).
        self.n_rep = m.lm.config.num_attention_heads // m.lm.config.num_key_value_heads
        self.sdpa_like_hf = attention == "sdpa" and m.dtype != torch.float32
        # Scripted (its `if` on the query length survives the trace), and only where it is used.
        self.sdpa = torch.jit.script(_sdpa_like_hf) if self.sdpa_like_hf else None
        # Dynamic int8 Linear quantizes its input with one scale per call, taken over all rows, so
        # a row subset would change the kept rows' values: prune the last layer for float only.
        self.prune_last = type(lm.layers[-1].self_attn.q_proj) is nn.Linear

    def run(self, embeds: torch.Tensor, position_ids: torch.Tensor, bias: torch.Tensor | None,
            past_k: torch.Tensor | None, past_v: torch.Tensor | None, keep: torch.Tensor | None = None):
        """keep: positions whose final hidden state is returned (None: the last one). The last layer
        of a float model still computes keys and values for every position (they go to the cache), but its query,
        attention, o_proj and MLP only for these rows. Every op there is row-wise, so the kept rows
        equal a full pass's up to float rounding (GEMM blocking): up to 1.5e-5 measured on the
        logits, tokens identical (the parity tests check it against HF's full forward).
        Below fp32 (sdpa_like_hf) the last layer's attention still runs over every query row and
        the rows are picked after it: the flash-attention kernel rounds a row differently in a
        block of 1 query row than in HF's blocks of up to 64, where bf16 Linear layers, norms and
        the MLP round each row alike however many there are (checked bit for bit against HF)."""
        h = embeds.to(self.dtype) * self.normalizer
        if bias is not None:  # None: every query sees every key (the *_visible methods)
            bias = bias.to(self.dtype)
        cos, sin = self.rotary(h, position_ids)
        ks, vs = [], []
        last = len(self.layers) - 1 if self.prune_last else -1
        pick = (lambda t: t[:, -1:]) if keep is None else (lambda t: t.index_select(1, keep))
        for i, layer in enumerate(self.layers):
            attn = layer.self_attn
            x = layer.input_layernorm(h)
            kv_shape = (x.shape[0], x.shape[1], -1, self.head_dim)
            k = attn.k_proj(x).view(kv_shape).transpose(1, 2)
            v = attn.v_proj(x).view(kv_shape).transpose(1, 2)
            if i == last and not self.sdpa_like_hf:  # only the wanted rows from here on
                h, x, q_cos, q_sin = pick(h), pick(x), pick(cos), pick(sin)
                if bias is not None:
                    bias = bias[:, :, -1:] if keep is None else bias.index_select(2, keep)
            else:
                q_cos, q_sin = cos, sin
            q = attn.q_proj(x).view(x.shape[0], x.shape[1], -1, self.head_dim).transpose(1, 2)
            q, k = _rope(q, q_cos, q_sin), _rope(k, cos, sin)
            if past_k is not None:
                k = torch.cat([past_k[i].to(self.dtype), k], dim=2)
                v = torch.cat([past_v[i].to(self.dtype), v], dim=2)
            ks.append(k)
            vs.append(v)
            # is_causal=False: without a bias HF's SDPA path would otherwise turn causal.
            if self.softcap is None and self.sdpa_like_hf:
                o = self.sdpa(q, k, v, bias, attn.scaling, self.n_rep)
                if i == last:  # only the wanted rows from here on (after attention, see above)
                    h, o = pick(h), pick(o)
            elif self.softcap is None:
                o, _ = self.attention(attn, q, k, v, bias, dropout=0.0, scaling=attn.scaling, is_causal=False)
            else:
                o, _ = eager_attention_forward(attn, q, k, v, bias, dropout=0.0, scaling=attn.scaling,
                                               softcap=self.softcap, is_causal=False)
            q_rows = o.shape[1] if self.sdpa_like_hf else x.shape[1]  # (fp32: its graph as before)
            o = attn.o_proj(o.reshape(x.shape[0], q_rows, -1))
            residual = h
            h = residual + layer.post_attention_layernorm(o)
            residual = h
            h = residual + layer.post_feedforward_layernorm(layer.mlp(layer.pre_feedforward_layernorm(h)))
        return (h if self.prune_last else pick(h)), ks, vs


def _soft_cap(logits: torch.Tensor, cap: float) -> torch.Tensor:
    """Gemma2's final-logit soft-cap, cap * tanh(x / cap); cap 0 means none."""
    if cap > 0.0:
        return torch.tanh(logits / cap) * cap
    return logits


def _cap_saturates(top: float, cap: float) -> bool:
    """Whether tanh may merge values near a top logit this far out (either sign): then only a
    comparison after capping every row is exact."""
    return abs(top) > 3.0 * cap


def _cap_tie_margin(x: torch.Tensor) -> torch.Tensor:
    """How far below x a logit must be so that it cannot tie with x after the soft-cap: where
    the cap does not saturate, tanh's slope keeps this relative gap far above fp32 rounding."""
    return 1e-3 * (1.0 + x.abs())


def _soft_capped_argmax(logits: torch.Tensor, cap: float, top: torch.Tensor) -> torch.Tensor:
    """argmax of _soft_cap(logits, cap), first index on ties; top = logits.max().

    Soft-caps only the rows within the tie margin of the top instead of the whole vocabulary
    (each full pass over 257216 logits costs ~0.1 ms), unless the cap saturates there."""
    if cap <= 0.0:
        return logits.argmax()
    if _cap_saturates(float(top), cap):
        return _soft_cap(logits, cap).argmax()
    near = torch.nonzero(logits >= top - _cap_tie_margin(top)).squeeze(1)
    return near[_soft_cap(logits.index_select(0, near), cap).argmax()]


class PlainGreedyHead(nn.Module):
    """argmax of the soft-capped LM head over the whole vocabulary (int8 and bf16 packages,
    whose own head is what the reference runs, and every head on a GPU). Returns i64[2] =
    (token, candidate rows = V), on the hidden state's device."""

    def __init__(self, lm_head: nn.Module, final_softcap: float | None) -> None:
        super().__init__()
        self.lm_head = lm_head
        self.softcap = float(final_softcap or 0.0)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        raw = self.lm_head(h)[0]
        logits = raw.float()
        V = logits.shape[0]
        lo, hi = torch.aminmax(logits)  # one pass; both propagate NaN
        if not bool(torch.isfinite(lo) & torch.isfinite(hi)):
            return torch.tensor([-1, V], device=h.device)
        if raw.dtype != torch.float32:
            # HF soft-caps in the model's dtype: in bf16, tanh's output keeps 8 bits and merges
            # logits that f32 keeps apart (a trained model's <loc> tokens 1907 and 1910 tied so),
            # and the argmax takes the first. The same here, over the whole row.
            return torch.stack([_soft_cap(raw, self.softcap).float().argmax(), torch.tensor(V, device=h.device)])
        return torch.stack([_soft_capped_argmax(logits, self.softcap, hi), torch.tensor(V, device=h.device)])


class ScreenedGreedyHead(nn.Module):
    """The exact greedy token of an fp32 LM head without reading the fp32 head at every step.

    The 257216-row head is most of a decode step's memory traffic (2.37 GB per step for the 3B
    model in fp32). An int8 copy (one scale per row) scores every row in a quarter of the bytes;
    a rigorous bound on that score's error keeps every row that could still be the maximum, and
    only those rows are scored again in fp32, in whole 64-row blocks (the GEMV then groups rows as
    the full head does: the values came out bit for bit the reference's in every test). The token
    is therefore the full head's argmax, first index on ties, not an approximation of it.

    The screen scores x in 7-bit digits with fbgemm's int8 GEMV, whose int32 sums are exact:
    x = s1 xi1 + r; and where the candidates left would cost more to re-score than a second read
    of the int8 head, r = s2 xi2 + r2 as well (x is then exact to ~1/8000 of its range). The bound
    uses the remainder's own norm, by Cauchy-Schwarz. The screen of earlier packages, a dynamic
    int8 Linear, bounded its activation rounding by range/254 * |W_r|_1 instead: 16x the rest on
    the small preset, and on the release-shaped layer3b weights it kept every row, so it never
    certified.

    Bound per row r, with l_r the fp32 logit the full head computes and A_r the screen's score:
      |l_r - A_r| <= X * c_r + Y * d_r,
      c_r = |W_r - deq_r|_2 + gamma_D |W_r|_2   (weight rounding; fp32 GEMV rounding, any order),
      d_r = |deq_r|_2,  X = |x|_2,  Y = |remainder|_2 + 6u (X + ...)  (digits; f32 rounding after
    the exact int32 sums), by Cauchy-Schwarz on each term (models/tests checks it row by row).
    Falls back to the full head when too many rows survive, the soft-cap nears saturation (tanh
    would then merge values the pre-cap comparison keeps apart), x is all zero, or x is not on the
    CPU (fbgemm is a CPU library).

    Costs: the int8 copy of the head in decoder.pt (V x D bytes: 33 MB here, 593 MB for the 3B
    head), prepacked for fbgemm.
    """

    def __init__(self, lm_head: nn.Linear, final_softcap: float | None, max_candidates: int = 4096) -> None:
        super().__init__()
        self.block = 64
        w = lm_head.weight
        if w.dtype != torch.float32 or not bool(torch.isfinite(w).all()):
            raise ValueError("the screened head needs a finite fp32 LM head")
        self.weight = w  # the same Parameter as the head: stored once in the package
        V, D = w.shape
        u = 2.0 ** -24
        gamma = D * u / (1 - D * u)
        up = torch.tensor(float("inf"))  # f64 -> f32, then one ulp up: never below the f64 value
        scale, q = torch.empty(V), torch.empty(V, D, dtype=torch.int8)
        c, d = torch.empty(V), torch.empty(V)
        chunk = 16384  # rows at a time in f64 (the 3B head has 593 M entries)
        for i in range(0, V, chunk):
            j = min(i + chunk, V)
            wd = w[i:j].detach().double()
            sc = (wd.abs().amax(1) / 127.0).float()  # the f32 scales the GEMM applies
            sc = torch.where(sc > 0, sc, torch.ones_like(sc))  # an all-zero row: q = 0
            qd = torch.round(wd / sc.double()[:, None]).clamp(-127, 127)
            deq = qd * sc.double()[:, None]
            scale[i:j], q[i:j] = sc, qd.to(torch.int8)
            c[i:j] = torch.nextafter(((wd - deq).norm(dim=1) + gamma * wd.norm(dim=1)).float(), up)
            d[i:j] = torch.nextafter(deq.norm(dim=1).float(), up)
        from torch.ao.nn.quantized.dynamic import Linear as DynamicInt8Linear

        # fbgemm's int8 GEMV with its activation quantization made exact: two zero-weight columns
        # carry -64 and 63, so its range rule picks scale 1, zero point 64, and the 7-bit digits
        # pass through unchanged (7 bits also cannot saturate pre-VNNI u8 x s8 pair sums).
        qw = torch._make_per_channel_quantized_tensor(
            torch.cat([q, torch.zeros(V, 2, dtype=torch.int8)], 1), scale.double(),
            torch.zeros(V, dtype=torch.int64), 0)
        self.int8 = DynamicInt8Linear(D + 2, V, bias_=False, dtype=torch.qint8)
        self.int8.set_weight_bias(qw, None)
        self.register_buffer("pads", torch.tensor([-64.0, 63.0], dtype=torch.float64))
        self._check_exact(q, scale)
        self.register_buffer("c", c)  # |l_r - A_r| <= X c_r + Y d_r (class docstring)
        self.register_buffer("d", d)
        self.c_max, self.d_max = float(self.c.max()), float(self.d.max())
        self.softcap = float(final_softcap or 0.0)
        self.max_candidates = max_candidates

    @torch.jit.unused
    def _check_exact(self, q: torch.Tensor, scale: torch.Tensor) -> None:
        """The bound assumes the GEMM passes the digits through unchanged (scale 1, zero point 64)
        and rounds only after exact int32 sums: checked here, on this libtorch and CPU, against
        f64 (an engine with another range rule would fail it)."""
        g = torch.Generator().manual_seed(0)
        rows = torch.randint(0, q.shape[0], (256,), generator=g)
        for extreme in (False, True):
            xi = torch.randint(-63, 64, (q.shape[1],), generator=g).double()
            if extreme:
                xi = torch.where(xi >= 0, 63.0, -63.0).double()
            got = self._score_digits(xi)[rows].double()
            want = (q[rows].double() @ xi) * scale[rows].double()
            tol = 4.0 * 2.0 ** -24 * (q[rows].double().abs() @ xi.abs()) * scale[rows].double()
            if not bool(((got - want).abs() <= tol).all()):
                raise RuntimeError(f"quantized engine {torch.backends.quantized.engine!r}: the int8 screen is not "
                                   "exact here; export with --quant-engine x86")

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        V = self.weight.shape[0]
        if not bool(torch.isfinite(h).all()):
            return torch.tensor([-1, 0])
        if h.device.type != "cpu" or float(h.abs().max()) == 0.0:
            return self._full(h)
        approx, X, Y, r, d1 = self._first_pass(h[0])
        cand = self._candidates(approx, X, Y)
        blocks = self._blocks(cand)
        # A second 7-bit pass over the remainder (the int8 head read again) costs V*D bytes;
        # re-scoring the candidates in fp32 costs 4*D bytes per row of each 64-row block.
        if cand.numel() > self.max_candidates or blocks.numel() * 256 > V:
            approx, Y = self._second_pass(approx, X, r, d1)
            cand = self._candidates(approx, X, Y)
            if cand.numel() > self.max_candidates:
                return self._full(h)
            blocks = self._blocks(cand)
        rows = (blocks[:, None] * self.block + torch.arange(self.block)[None, :]).flatten()
        rows = rows[rows < V]
        logits = nn.functional.linear(h, self.weight.index_select(0, rows))[0]
        if self.softcap > 0.0 and _cap_saturates(float(logits.max()), self.softcap):
            return self._full(h)
        return torch.stack([rows[_soft_cap(logits, self.softcap).argmax()], torch.tensor(cand.numel())])

    def _digit(self, v: torch.Tensor) -> tuple[torch.Tensor, float, torch.Tensor]:
        """One screening pass over v (f64, [D]): (A, s, xi) with xi = round(v / s) in [-63, 63]
        and A_r = s * (xi . deq_r) up to f32 rounding after the exact int32 sums."""
        s = float(torch.tensor(float(v.abs().max()) / 63.0, dtype=torch.float32))  # exact in f32
        if s == 0.0:
            return torch.zeros(self.weight.shape[0]), 0.0, torch.zeros_like(v)
        xi = torch.round(v / s).clamp(-63.0, 63.0)
        return self._score_digits(xi).mul_(s), s, xi

    def _score_digits(self, xi: torch.Tensor) -> torch.Tensor:
        """xi . deq_r for every row r, xi integers in [-63, 63] (f64, [D]): the pad columns make
        the GEMM's own activation quantization the identity on them."""
        return self.int8(torch.cat([xi, self.pads]).float()[None])[0]

    def _candidates(self, approx: torch.Tensor, X: float, Y: float) -> torch.Tensor:
        """Rows whose exact logit may be the maximum (or tie with it after the soft-cap), given
        |l_r - approx_r| <= X c_r + Y d_r."""
        top = approx.max()
        # One threshold pass over the vocabulary first: with B the loosest row bound, a row that
        # can still win has approx >= top - 2B (- the cap's tie margin); per-row bounds for those.
        slack = 2.0 * (X * self.c_max + Y * self.d_max) * (1.0 + 2.0 ** -16)
        if self.softcap > 0.0:
            slack = slack + float(_cap_tie_margin(top.abs() + slack))
        rough = self._at_least(approx, top - slack)
        near = approx.index_select(0, rough)
        near_b = (self.c.index_select(0, rough) * X + self.d.index_select(0, rough) * Y) * (1.0 + 2.0 ** -16)
        lo = (near - near_b).max()  # a lower bound on the maximum exact logit
        if self.softcap > 0.0:  # rows that could tie with the maximum after capping stay in too
            lo = lo - _cap_tie_margin(lo)
        return rough.masked_select(near + near_b >= lo)

    def _at_least(self, approx: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
        """Rows r with approx_r >= threshold, ascending: nonzero(approx >= threshold), through the
        64-row blocks' maxima first (0.3 against 1.2 ms over 257216 rows: nonzero on the whole
        mask is the slow part, and only a few blocks qualify)."""
        V = approx.shape[0]
        full = V - V % self.block
        bmax = approx[:full].view(-1, self.block).amax(1)
        blk = torch.nonzero(bmax >= threshold).squeeze(1)
        rows = (blk[:, None] * self.block + torch.arange(self.block)[None, :]).flatten()
        if full < V:
            rows = torch.cat([rows, torch.arange(full, V)])
        return rows.masked_select(approx.index_select(0, rows) >= threshold)

    def _blocks(self, cand: torch.Tensor) -> torch.Tensor:
        return torch.unique(torch.div(cand, self.block, rounding_mode="floor"))

    def _first_pass(self, x: torch.Tensor) -> tuple[torch.Tensor, float, float, torch.Tensor, float]:
        """(A, X, Y, r, |r|) with x = s1 xi1 + r and |l_r - A_r| <= X c_r + Y d_r."""
        xd = x.double()
        X = float(xd.norm()) * (1.0 + 1e-12)
        approx, s1, xi1 = self._digit(xd)
        r = xd - s1 * xi1
        d1 = float(r.norm()) * (1.0 + 1e-12)
        return approx, X, d1 + 6.0 * 2.0 ** -24 * (X + d1), r, d1

    def _second_pass(self, approx: torch.Tensor, X: float, r: torch.Tensor, d1: float) -> tuple[torch.Tensor, float]:
        """(A, Y) refined by a pass over r = s2 xi2 + r2 (A is updated in place)."""
        approx2, s2, xi2 = self._digit(r)
        d2 = float((r - s2 * xi2).norm()) * (1.0 + 1e-12)
        return approx.add_(approx2), d2 + 6.0 * 2.0 ** -24 * (X + 2.0 * d1 + d2)

    @torch.jit.export
    def screen(self, x: torch.Tensor, passes: int) -> tuple[torch.Tensor, float, float]:
        """(A, X, Y) after 1 or 2 passes, for a finite nonzero x [D] (for the tests)."""
        approx, X, Y, r, d1 = self._first_pass(x)
        if passes == 2:
            approx, Y = self._second_pass(approx, X, r, d1)
        return approx, X, Y

    def _full(self, h: torch.Tensor) -> torch.Tensor:
        logits = nn.functional.linear(h, self.weight)[0]
        return torch.stack([_soft_capped_argmax(logits, self.softcap, logits.max()), torch.tensor(logits.shape[0])])


def greedy_head(m: VCoTModel) -> torch.jit.ScriptModule:
    """The scripted greedy-token head for `Decoder.next_token` (data-dependent control flow, so
    scripted rather than traced)."""
    head = m.lm.lm_head
    if (isinstance(head, nn.Linear) and head.weight.dtype == torch.float32 and head.bias is None
            and head.weight.device.type == "cpu"):  # on a GPU the full head is cheap; fbgemm is CPU-only
        return torch.jit.script(ScreenedGreedyHead(head, m.final_softcap))
    return torch.jit.script(PlainGreedyHead(head, m.final_softcap))


class Decoder(nn.Module):
    def __init__(self, m: VCoTModel, attention: str) -> None:
        super().__init__()
        self.core = _Layers(m, attention)
        self.lm_head = m.lm.lm_head
        self.final_softcap = float(m.final_softcap or 0.0)
        self.greedy_head = greedy_head(m)

    def forward(self, inputs_embeds, position_ids, attn_bias, past_k, past_v):
        h, ks, vs = self.core.run(inputs_embeds, position_ids, attn_bias, past_k, past_v)
        logits = _soft_cap(self.lm_head(self.core.norm(h[:, -1])), self.final_softcap)  # like logits_to_keep=1
        return logits.float(), torch.stack(ks).float(), torch.stack(vs).float()

    def next_token(self, inputs_embeds, position_ids, attn_bias, past_k, past_v):
        """The greedy step the runtime uses: (i64[2] = (token or -1 for non-finite, candidate rows), k, v)."""
        h, ks, vs = self.core.run(inputs_embeds, position_ids, attn_bias, past_k, past_v)
        tok = self.greedy_head(self.core.norm(h[:, -1]))  # in the model's dtype, as forward's head
        return tok, torch.stack(ks).float(), torch.stack(vs).float()

    def next_token_visible(self, inputs_embeds, position_ids, past_k, past_v):
        """next_token where every query sees every key (decode steps; a prefix-bidirectional
        prompt): no bias at all. SDPA without a mask is bit-identical to an all-zero one and
        skips reading it (0.8 of 5.0 ms per layer of the 539-token turn 2)."""
        return self.next_token(inputs_embeds, position_ids, None, past_k, past_v)


class Grasp(nn.Module):
    def __init__(self, m: VCoTModel, attention: str) -> None:
        super().__init__()
        self.core = _Layers(m, attention)
        self.head = m.action_head

    def forward(self, inputs_embeds, position_ids, attn_bias, action_index):
        # Only the A action rows leave the last layer; RMSNorm is per position too.
        h, _, _ = self.core.run(inputs_embeds, position_ids, attn_bias, None, None, keep=action_index)
        return self.head(self.core.norm(h[0])).float()

    def visible(self, inputs_embeds, position_ids, action_index):
        return self.forward(inputs_embeds, position_ids, None, action_index)


class DecoderWithGrasp(nn.Module):
    """decoder.pt for MLP-head packages: `forward` is the decoder, and a second method `grasp`
    (the `Grasp` wrapper's forward) runs turn 2 into the action head over the SAME weight tensors
    (TorchScript stores shared tensors once; the runtime calls it with `method_is("grasp", ..)`).
    """

    def __init__(self, m: VCoTModel, attention: str) -> None:
        super().__init__()
        self.decoder = Decoder(m, attention)
        self.action = Grasp(m, attention)

    def forward(self, inputs_embeds, position_ids, attn_bias, past_k, past_v):
        return self.decoder(inputs_embeds, position_ids, attn_bias, past_k, past_v)

    def next_token(self, inputs_embeds, position_ids, attn_bias, past_k, past_v):
        return self.decoder.next_token(inputs_embeds, position_ids, attn_bias, past_k, past_v)

    def next_token_visible(self, inputs_embeds, position_ids, past_k, past_v):
        return self.decoder.next_token_visible(inputs_embeds, position_ids, past_k, past_v)

    def grasp(self, inputs_embeds, position_ids, attn_bias, action_index):
        return self.action(inputs_embeds, position_ids, attn_bias, action_index)

    def grasp_visible(self, inputs_embeds, position_ids, action_index):
        """grasp for a prefix-bidirectional prompt: no bias (see Decoder.next_token_visible)."""
        return self.action.visible(inputs_embeds, position_ids, action_index)


# --- Export --------------------------------------------------------------------------------------
def prepare_model(ckpt: Path, dtype_name: str, head: str | None, attn_softcap: float | None,
                  quantize: str | None, progress: bool = False, attention: str | None = None,
                  quant_engine: str | None = None, tokenizer: Path | None = None,
                  adapter: Path | None = None, keep_float: tuple[str, ...] = ()) -> VCoTModel:
    """Load the checkpoint and, for int8, make the nn.Linear layers of the vision tower, the
    decoder, the LM head and the action head torch.ao dynamic int8 (the projector, a bare Linear,
    stays fp32) as they load (common.StreamingInt8: the fp32 model never exists whole), and round
    the token embedding to int8 rows (the package stores it so: EmbedTokensInt8).

    `keep_float`: name parts of Linear layers left fp32. Gemma2's `down_proj` is the one worth
    keeping: its input (gelu(gate) x up) has the outliers that a per-tensor dynamic activation
    scale loses, and on the trained sees-fast it alone cost 3.7 points of unseen-background
    success (docs/trained-model.md)."""
    # Before anything is quantized: int8 Linear layers and the fp32 screened head's int8 copy
    # pack for the engine current then.
    set_quant_engine(resolve_quant_engine(quant_engine, quantize))
    if quantize and progress:
        log("[int8] dynamic quantization of each nn.Linear as it loads"
            + (f" (fp32 kept: {', '.join(keep_float)})" if keep_float else ""))
    m = load_checkpoint(ckpt, dtype_from_name(dtype_name), head, attn_softcap, progress=progress, attention=attention,
                        tokenizer_dir=tokenizer, adapter_dir=adapter,
                        int8_keep_float=tuple(keep_float) if quantize else None)
    if quantize and m.lm.model.embed_tokens.weight.dtype == torch.float32:
        round_embedding_to_int8_rows(m)  # after the (tied) head took its own int8 copy
    return m


def use_graspd_ops(m: VCoTModel) -> list[str]:
    """Swap HF's tanh-GELU (SigLIP's and Gemma2's MLPs) for graspd::gelu_tanh, and Gemma2's
    RMSNorms for graspd::rms_norm, which the graspd runtime runs with its own CPU kernels (GELU
    ~3.5x ATen's; the norm one pass instead of 7 ops). In Python they are ATen's ops, so the
    package's Python-side arithmetic is unchanged. Returns the graspd ops the modules now call."""
    used: list[str] = []
    for mod in (m.vision, m.lm):
        for sub in list(mod.modules()):
            for attr, child in list(sub.named_children()):
                kind = type(child).__name__
                if kind in ("GELUTanh", "PytorchGELUTanh"):  # SiglipMLP.activation_fn, Gemma2MLP.act_fn
                    setattr(sub, attr, GraspdGeluTanh())
                    used.append(GraspdGeluTanh.OP)
                elif kind == "Gemma2RMSNorm":  # the 4 per layer and the final norm
                    setattr(sub, attr, GraspdRMSNorm(child))
                    used.append(GraspdRMSNorm.OP)
    return sorted(set(used))


def _freeze(traced: torch.jit.ScriptModule, methods: list[str], device: str) -> torch.jit.ScriptModule:
    """torch.jit.freeze on the CPU. Elsewhere freeze's own two steps without its graph passes
    (run_frozen_optimizations): on CUDA those include FrozenConcatLinear, which merges linears
    with a bias that share an input (SigLIP's q/k/v) into one GEMM of another shape, and so
    rounds differently from HF's three (it skips CPU weights: CPU packages are unchanged)."""
    if torch.device(device).type == "cpu":
        return torch.jit.freeze(traced, preserved_attrs=methods)
    frozen = torch.jit.RecursiveScriptModule(torch._C._freeze_module(traced._c, methods))
    torch.jit.RecursiveScriptModule._finalize_scriptmodule(frozen)
    return frozen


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
        # Freezing inlines the weights as constants and drops the attribute lookups: the same
        # values bit for bit; SigLIP 17.5 -> 14.0 ms from Python (profiling executor), about
        # 0.5 ms from Rust, where the graph executor's optimisation is off anyway.
        methods = [k for k in example if k != "forward"] if isinstance(example, dict) else []
        traced = _freeze(traced.eval(), methods, device)
    fname = f"{name}.pt"
    traced.save(str(out / fname))
    log(f"[{name}] saved {fname} ({(out / fname).stat().st_size / 1e6:.1f} MB, {time.perf_counter() - t:.1f} s)")
    return fname


def export(ckpt: Path, out: Path, dtype_name: str = "fp32", quantize: str | None = None, device: str = "cpu",
           head: str | None = None, mask: str = "prefix_bidirectional", attn_softcap: float | None = None,
           attention: str | None = None, quant_engine: str | None = None, tokenizer: Path | None = None,
           adapter: Path | None = None, keep_float: tuple[str, ...] = (), manifest_name: str = MANIFEST) -> dict:
    """Checkpoint folder (+ PaliGemma2 tokenizer folder, + LoRA adapter) -> model package in `out`.

    The manifest is written last, as `manifest_name`: `main` names it UNVERIFIED_MANIFEST and renames
    it to `manifest.json` only once the parity check passes, so an export or check that dies half way
    (the 3B check was OOM-killed once) leaves no package that graspd would load."""
    quant_engine = resolve_quant_engine(quant_engine, quantize)  # recorded in the manifest
    set_quant_engine(quant_engine)  # an engine this libtorch lacks fails here, before the slow load
    if quantize and dtype_name != "fp32":
        raise SystemExit("--quantize int8 works on fp32 weights (torch.ao dynamic quantization); use --dtype fp32")
    if quantize and device != "cpu":
        raise SystemExit("--quantize int8 is CPU-only (torch.ao dynamic quantized Linear has no CUDA kernel)")
    try:  # the model's own config then selects HF's attention function for SigLIP and Gemma2 alike
        attention = resolve_attention(attention, attn_softcap)
    except ValueError as e:
        raise SystemExit(f"--attention: {e}") from None
    if mask not in MASK_MODES:
        raise SystemExit(f"--mask must be one of {MASK_MODES}")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # an older package's manifest must not describe new files
    log(f"[load] {ckpt} as {dtype_name}")
    m = prepare_model(ckpt, dtype_name, head, attn_softcap, quantize, progress=True, attention=attention,
                      quant_engine=quant_engine, tokenizer=tokenizer, adapter=adapter, keep_float=keep_float)
    tc = m.lm.config
    log(f"[load] head={m.head} D={tc.hidden_size} layers={tc.num_hidden_layers} vocab={tc.vocab_size} "
        f"tied_head={m.tied_head} ({time.perf_counter() - t0:.1f} s)")
    for mod in (m.vision, m.projector, m.lm, m.action_head):
        if mod is not None:
            mod.to(device)
    custom_ops = sorted({*use_graspd_ops(m), ROPE_OP})  # every decoder layer calls _rope

    D, NL, Hkv, hd = tc.hidden_size, tc.num_hidden_layers, tc.num_key_value_heads, tc.head_dim
    dev = torch.device(device)
    files: dict[str, str] = {}
    files["encode_images"] = _trace("encode_images", EncodeImages(m), (torch.randn(1, 3, IMAGE_SIZE, IMAGE_SIZE, device=dev),), out, device)
    probe_ids = torch.tensor([[m.ids.bos, m.ids.newline, m.ids.image]], device=dev)
    if quantize:
        files["embed_rows"] = write_embed_rows(m, out)
        rows = m.lm.model.embed_tokens.graspd_int8_rows[0]
        files["embed_tokens"] = _trace("embed_tokens", EmbedTokensInt8(m), (probe_ids, rows), out, device)
    else:
        files["embed_tokens"] = _trace("embed_tokens", EmbedTokens(m), (probe_ids,), out, device)
    # Trace with P>0 and T>1 so neither dimension is specialised (both generalise: prefill P=0, step T=1).
    P, T = 5, 3
    ex = (torch.randn(1, T, D, device=dev) * D ** -0.5, torch.arange(P + 1, P + T + 1, device=dev)[None],
          torch.zeros(1, 1, T, P + T, device=dev), torch.randn(NL, 1, Hkv, P, hd, device=dev),
          torch.randn(NL, 1, Hkv, P, hd, device=dev))
    ex_v = (ex[0], ex[1], ex[3], ex[4])  # next_token_visible: no bias
    log(f"[decoder] {NL} layers")
    if m.head == "mlp":
        L = 7
        ex_g = (torch.randn(1, L, D, device=dev) * D ** -0.5, torch.arange(1, L + 1, device=dev)[None],
                torch.zeros(1, 1, L, L, device=dev), torch.tensor([2, 3, 5], device=dev))
        # One module, two methods over the same weights: a separate grasp.pt would hold a
        # second copy of every decoder layer (about 5 GB for the released 3B model).
        ex_gv = (ex_g[0], ex_g[1], ex_g[3])
        files["decoder"] = _trace("decoder", DecoderWithGrasp(m, attention),
                                  {"forward": ex, "next_token": ex, "next_token_visible": ex_v, "grasp": ex_g,
                                   "grasp_visible": ex_gv}, out, device)
    else:
        files["decoder"] = _trace("decoder", Decoder(m, attention),
                                  {"forward": ex, "next_token": ex, "next_token_visible": ex_v}, out, device)
    # The tokenizer as loaded: the checkpoint's own, or PaliGemma2's with <action> (and <pos>) added.
    m.tokenizer.save(str(out / "tokenizer.json"))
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
        "image_tokens": m.image_tokens,
        "image_size": IMAGE_SIZE,
        "working_size": WORKING_SIZE,
        "num_action_tokens": NUM_ACTION_TOKENS,
        "angle_bins": ANGLE_BINS,
        "token_ids": m.ids.as_manifest(),
        "mask": mask,
        "attn_softcap": attn_softcap,
        "attention": attention,
        "final_softcap": m.final_softcap,
        "dtype": dtype_name,
        "quantization": "dynamic_int8" if quantize else None,
        "quant_engine": quant_engine,
        "int8_float_layers": sorted(keep_float) if quantize else [],
        "embedding": "int8_rows" if quantize else dtype_name,
        "image_mean": list(IMAGE_MEAN),
        "image_std": list(IMAGE_STD),
        "source_checkpoint_sha256": checkpoint_sha256(ckpt, m.adapter.files if m.adapter else []),
        "custom_ops": custom_ops,
        "files": files,
    }
    (out / manifest_name).write_text(json.dumps(manifest, indent=2) + "\n")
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


def in_fresh_process(fn, *args, **kwargs):
    """`fn(*args, **kwargs)` in a new Python process; its result (or exception) comes back here.

    Each heavy step of a CLI export (the export, the reference query, the package query) runs in its
    own process, so one step's memory is the OS's again before the next starts. In one process it was
    not: the 3B int8 parity check was OOM-killed at 23.1 GiB although each step holds one model
    (freed tensors stay in the allocator's arenas, and frozen TorchScript graphs keep their weights
    as constants in the global compilation unit). A step killed for memory raises BrokenProcessPool."""
    ctx = multiprocessing.get_context("spawn")  # no fork: the child must not inherit the parent's heap
    with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        return pool.submit(fn, *args, **kwargs).result()


def _threaded(threads: int, fn, *args, **kwargs):
    """`fn(*args, **kwargs)` on `threads` threads, and this process's peak resident set (GiB)."""
    torch.set_num_threads(threads)
    out = fn(*args, **kwargs)
    return out, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2  # Linux: KiB


def reference_query(ckpt: Path, image: Path, obj: str, dtype_name: str, head: str | None, mask: str,
                    attn_softcap: float | None, quantize: str | None = None, attention: str | None = None,
                    quant_engine: str | None = None, tokenizer: Path | None = None, adapter: Path | None = None,
                    keep_float: tuple[str, ...] = ()) -> QueryResult:
    """HF's forward (reference.py) on the checkpoint prepared as the export prepared it."""
    model = prepare_model(ckpt, dtype_name, head, attn_softcap, quantize, attention=attention,
                          quant_engine=quant_engine, tokenizer=tokenizer, adapter=adapter, keep_float=keep_float)
    return run_query(HFRunner(model, mask), image, obj)


def package_query(pkg: Path, image: Path, obj: str, manifest_name: str = MANIFEST) -> QueryResult:
    return run_query(TorchScriptRunner(pkg, manifest_name=manifest_name), image, obj)


def verify(ckpt: Path, pkg: Path, image: Path, obj: str, dtype_name: str, head: str | None, mask: str,
           attn_softcap: float | None, quantize: str | None = None, attention: str | None = None,
           quant_engine: str | None = None, tokenizer: Path | None = None, adapter: Path | None = None,
           keep_float: tuple[str, ...] = (), manifest_name: str = MANIFEST, threads: int = 1,
           peaks: dict[str, float] | None = None) -> dict:
    """Run one query through the HF reference and through the package's TorchScript modules, each in
    its own process (one model in memory at a time: the fp32 3B is 12 GB), and compare them.
    `peaks` gets each process's peak resident set (GiB) as "reference" and "package".

    For an int8 package the reference runs HF's forward on the same dynamically quantized modules,
    so this checks the export itself; the int8-vs-fp32 difference is a separate question.
    """
    peaks = {} if peaks is None else peaks
    ref, peaks["reference"] = in_fresh_process(_threaded, threads, reference_query, ckpt, image, obj, dtype_name,
                                               head, mask, attn_softcap, quantize, attention, quant_engine,
                                               tokenizer, adapter, keep_float)
    got, peaks["package"] = in_fresh_process(_threaded, threads, package_query, pkg, image, obj, manifest_name)
    rep = compare(ref, got)
    log("[verify] " + json.dumps(rep))
    return rep


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True,
                    help="checkpoint folder as the official save_pretrained writes it (or graspd's older layout)")
    ap.add_argument("--tokenizer", type=Path,
                    help="PaliGemma2's tokenizer folder (google/paligemma2-3b-mix-224); required when the "
                         "checkpoint has no tokenizer.json, as official ones do not. <action> (and the <pos> "
                         "tokens for LM_new) are added as the official processor adds them")
    ap.add_argument("--adapter", type=Path, help="PEFT LoRA adapter folder, merged into the checkpoint's weights")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32")
    ap.add_argument("--quantize", choices=["int8"])
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--head", choices=["mlp", "lm", "lm_new"],
                    help="override arch_config.action_head (MLP, LM_pretrained, LM_new)")
    ap.add_argument("--mask", choices=MASK_MODES, default=None,
                    help="recorded in the manifest; the runtime builds attn_bias accordingly (spec §6.4). "
                         "Default: the mask the checkpoint was trained with (config.json graspd_training.mask, "
                         "written by train.py), else prefix_bidirectional")
    ap.add_argument("--attn-softcap", type=float, default=None,
                    help="bake in Gemma2's attention soft-cap (e.g. 50); default off like the reference eval")
    ap.add_argument("--attention", choices=ATTENTION_MODES,
                    help="HF attention backend traced into the package: sdpa (what the released model's "
                         "inference runs, §6.4; the default) or eager (the default with --attn-softcap)")
    ap.add_argument("--quant-engine", choices=["onednn", "x86", "fbgemm"],
                    help="libtorch quantized engine for --quantize int8 (default: onednn if available and the "
                         "CPU has VNNI/AMX, else x86); "
                         "recorded in the manifest, the runtime selects it before loading")
    ap.add_argument("--keep-float", action="append", default=[], metavar="NAME",
                    help="--quantize int8: Linear layers whose module name contains NAME stay fp32 (repeatable; "
                         "e.g. down_proj, see prepare_model); recorded in the manifest as int8_float_layers")
    ap.add_argument("--verify-image", type=Path, help="image for the post-export parity check")
    ap.add_argument("--verify-object", default="cup")
    ap.add_argument("--no-verify", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.keep_float and not args.quantize:
        sys.exit("export: --keep-float names layers to leave out of --quantize int8; there is no --quantize here")
    if args.mask is None:
        trained = json.loads((args.checkpoint / "config.json").read_text()).get("graspd_training") or {}
        args.mask = trained.get("mask", "prefix_bidirectional")
    checked = not args.no_verify and args.device == "cpu"
    peaks: dict[str, float] = {}  # each step's peak resident set, GiB (the export's last line)

    def done(what: str) -> None:
        steps = ", ".join(f"{k} {v:.2f}" for k, v in peaks.items())
        log(f"[done] {args.out}: {what}; peak resident {max(peaks.values()):.2f} GiB ({steps})")

    try:  # in its own process: the parity check below then starts with this one's memory returned
        _, peaks["export"] = in_fresh_process(_threaded, args.threads, export, args.checkpoint, args.out, args.dtype, args.quantize,
                         args.device, args.head, args.mask, args.attn_softcap, args.attention, args.quant_engine,
                         args.tokenizer, args.adapter, tuple(args.keep_float),
                         manifest_name=UNVERIFIED_MANIFEST if checked else MANIFEST)
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f"export: {e}")
    except concurrent.futures.process.BrokenProcessPool:
        sys.exit("export: the export process died (killed for memory?); no package was written")
    if not checked:
        if not args.no_verify:
            log("[verify] skipped: the Python parity check runs on CPU packages")
        done("not verified")
        return
    image = args.verify_image
    if image is None:
        from .scene import tabletop_scene

        import tempfile

        image = Path(tempfile.mkdtemp()) / "verify_scene.png"  # not inside the package
        tabletop_scene(seed=0).save(image)
    try:
        rep = verify(args.checkpoint, args.out, image, args.verify_object, args.dtype, args.head, args.mask,
                     args.attn_softcap, args.quantize, args.attention, args.quant_engine, args.tokenizer,
                     args.adapter, tuple(args.keep_float), manifest_name=UNVERIFIED_MANIFEST, threads=args.threads,
                     peaks=peaks)
    except concurrent.futures.process.BrokenProcessPool:
        sys.exit(f"[verify] the parity check's process died (killed for memory?); the manifest stays "
                 f"{UNVERIFIED_MANIFEST}, which graspd does not load")
    if not all(v for k, v in rep.items() if k.endswith("_equal")):
        sys.exit(f"[verify] PARITY FAILURE: the package does not reproduce the reference (see above); "
                 f"its manifest stays {UNVERIFIED_MANIFEST}, which graspd does not load")
    (args.out / UNVERIFIED_MANIFEST).rename(args.out / MANIFEST)
    done("verified against the reference")


if __name__ == "__main__":
    main()
