#!/usr/bin/env python3
"""Train or fine-tune a VCoT-Grasp checkpoint with the official recipe (training doc §1-§3).

    train.py --init preset:learn --data DIR --out CKPT --train all --steps 3000   # from scratch
    train.py --init CKPT --data cell.xml --images frames/ --out CKPT2              # fine-tune (SigLIP frozen)

* Samples: single-turn detect (`detect {obj}` -> 4 `<loc>` tokens of the ground-truth box) and
  grasp (W + the §3 crop around the ground-truth box, `grasp the {obj}` + 22 `<action>`) mixed;
  `--bbox-ratio` keeps that fraction of the detect samples (train.sh: 0.5).
* Loss = token CE (suffix tokens + `<eos>`, fp32, final soft-cap applied) + L1(x, y, w, h)/416
  + 0.1 x CE over the 18 angle bins (MLP head); the LM head learns its 5 `<loc>` tokens by CE.
* Attention: PaliGemma's prefix-LM mask (prefix both ways, suffix causal), no attention
  soft-cap, SDPA: the convention the released model's inference ran and export.py bakes in by
  default. It is written into config.json (`graspd_training.mask`), and export.py takes it from
  there. (The official run trained causally under flash-attention 2, §6.4: `--mask causal`.)
* What trains (`--train`): vision,projector,embeddings,lm,head; the official default leaves the
  SigLIP tower frozen. A from-scratch preset must train everything: `--train all`.
* AdamW, cosine schedule with warm-up (3 %), weight decay 0, gradient clipping; `--device cuda`
  runs bf16 autocast; `--grad-checkpointing`; `--lora R` trains rank-R adapters on the decoder's
  projections (merged into the weights on save, so the layout stays the released one).
* From scratch (not the official recipe, each off by default): `--aux-objectness W`, a
  training-only BCE on which of W's patches hold the named object (ObjectnessProbe, not saved);
  `--aux-grasp-loc W`, a training-only `<loc>` CE on the grasp tokens (grasp_loc_loss, not saved);
  `--angle-weight` (official 0.1); `--loc-sigma`; `--bbox-ratio` above 1 (repeated detect samples); `--batch-by-kind`.
* Deterministic on CPU for a given seed and thread count (sample order, detect subset and
  initialisation all come from --seed; deterministic kernels). `--resume CKPT/checkpoint-N`
  continues a run bit for bit.
Output: CKPT/{config.json, tokenizer.json, model.safetensors, train_log.jsonl} and, every
--save-every steps, CKPT/checkpoint-N/ (the same plus trainer_state.pt).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import checkpoint as make_checkpoint
from .checkpoint import PRESETS, Preset
from .common import ANGLE_BINS, LOC_COUNT, NUM_ACTION_TOKENS, VCoTModel, checkpoint_head, load_checkpoint, log
from .train_data import IGNORE, SampleSet, collate, read_any, split_by_image

# From-scratch presets (docs/trained-model.md): small enough to learn on a 2-core CPU, the
# VCoT architecture throughout (SigLIP-style ViT on 224 px, 14-px patches unless a preset says
# otherwise; Gemma2 decoder; either head), the tiny tokenizer (named objects tokenize in 1-2 pieces).
LEARN_PRESETS = {
    "learn": Preset(base_vocab=1024, newline_id=None, vision_hidden=64, vision_inter=128, vision_layers=2,
                    vision_heads=2, text_hidden=96, text_inter=192, text_layers=2, text_heads=4,
                    text_kv_heads=2, head_dim=24, vocab_pad_multiple=64, head_hidden=64),
    # runs 1-5 of docs/trained-model.md (MLP head): a wider, deeper ViT (grounding
    # a colour word in clutter is the hard part) and a wider decoder; still ~2 MB of weights.
    "sees": Preset(base_vocab=1024, newline_id=None, vision_hidden=96, vision_inter=192, vision_layers=3,
                   vision_heads=3, text_hidden=128, text_inter=256, text_layers=2, text_heads=4,
                   text_kv_heads=2, head_dim=32, vocab_pad_multiple=64, head_hidden=128),
    # graspd's default model (models/trained/sees-fast, with the LM head). 28-px patches: 64
    # image tokens per image instead of 256, so a grasp query's decoder runs over ~150
    # positions instead of ~540 and a training step costs about a quarter; the saved compute
    # buys a 4-layer decoder (finding the named object's patches and reading their position can
    # sit in different layers) and several times the steps in the same wall time.
    "sees-fast": Preset(base_vocab=1024, newline_id=None, vision_hidden=128, vision_inter=256, vision_layers=3,
                        vision_heads=4, text_hidden=128, text_inter=256, text_layers=4, text_heads=4,
                        text_kv_heads=2, head_dim=32, vocab_pad_multiple=64, head_hidden=128, patch_size=28),
}
PARTS = ("vision", "projector", "embeddings", "lm", "head")
OFFICIAL_PARTS = ("projector", "embeddings", "lm", "head")  # SigLIP frozen (training doc §3)


# --- Checkpoint folders ----------------------------------------------------------------------
def write_checkpoint_folder(out: Path, config: dict, tokenizer_json: Path, weights: dict[str, torch.Tensor]) -> None:
    """The one place a trained checkpoint is written (config.json, tokenizer.json, model.safetensors),
    in the layout common.load_checkpoint and export.py read."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "model.safetensors.tmp"
    save_file({k: v.detach().float().contiguous().cpu() for k, v in weights.items()}, str(tmp), metadata={"format": "pt"})
    os.replace(tmp, out / "model.safetensors")
    if tokenizer_json.resolve() != (out / "tokenizer.json").resolve():
        shutil.copyfile(tokenizer_json, out / "tokenizer.json")
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")


def state_weights(m: VCoTModel) -> dict[str, torch.Tensor]:
    """The released key names (spec §6.1); a tied head is not written (the loader re-ties it)."""
    w: dict[str, torch.Tensor] = {}
    for prefix, mod in (("image_encoder.vision_model.", m.vision), ("image_projector.linear.", m.projector),
                        ("language_model.", m.lm), ("action_head.", m.action_head)):
        if mod is None:
            continue
        for k, v in mod.state_dict().items():
            if m.tied_head and prefix == "language_model." and k == "lm_head.weight":
                continue
            w[prefix + k] = v
    return w


def init_from_preset(name: str, head: str, seed: int, workdir: Path) -> Path:
    """A fresh checkpoint of a preset (make_checkpoint's layout and tokenizer), re-initialised for
    training (see reinit)."""
    PRESETS.update(LEARN_PRESETS)
    if name not in PRESETS:
        raise SystemExit(f"--init preset:{name}: unknown preset (have {sorted(PRESETS)})")
    make_checkpoint.write_checkpoint(workdir, name, head, seed, demo=False, layout="graspd")
    return workdir


PE_SCALE = 0.1


def fourier_code(p: torch.Tensor, dim: int) -> torch.Tensor:
    """[sin | cos] of positions p (in ViT patch units) at wavelengths 64 * 2^(-j/4) patches,
    j < dim // 2: the one code shared by the ViT's position embeddings (integer patch
    centres, the longer wavelengths) and the `<loc>` rows (any coordinate, more frequencies),
    so reading an object's patch position out as `<loc>` logits is linear from the start."""
    j = torch.arange(dim // 2, dtype=torch.float64)
    ang = p[:, None].double() * (2 * math.pi / (64.0 * 2.0 ** (-j / 4)))[None]
    out = torch.zeros(len(p), dim, dtype=torch.float64)
    out[:, :2 * len(j)] = torch.cat([ang.sin(), ang.cos()], 1)
    return out.float()


@torch.no_grad()
def reinit(m: VCoTModel, seed: int) -> None:
    """Training init for a from-scratch preset: fan-in-scaled linears (make_checkpoint's random
    weights are shaped for parity tests: sharpened q/k, offset norms), unit norms, 2-D sin-cos position
    embeddings for the ViT, and `<loc>` rows in the embedding and the LM head that hold the same
    Fourier code of the bin's coordinate (fourier_code), so neighbouring bins start with
    neighbouring logits and a patch's position maps linearly onto them. All stay trainable."""
    g = torch.Generator().manual_seed(seed)
    for mod in [m.vision, m.projector, m.lm, m.action_head]:
        if mod is None:  # the LM head variant
            continue
        for name, sub in mod.named_modules():
            if isinstance(sub, (nn.Linear, nn.Conv2d)):
                fan_in = sub.weight[0].numel()
                # unit-variance inputs to each projection, so attention scores start O(1) and the
                # rotary positions already tell the 22 <action> slots apart; residual-branch
                # outputs start small so the stream stays stable
                std = fan_in ** -0.5 * (0.3 if name.endswith(("o_proj", "out_proj", "down_proj", "fc2")) else 1.0)
                sub.weight.copy_(torch.randn(sub.weight.shape, generator=g) * std)
                if sub.bias is not None:
                    sub.bias.zero_()
            elif isinstance(sub, nn.LayerNorm):
                sub.weight.fill_(1.0)
                sub.bias.zero_()
            elif type(sub).__name__ == "Gemma2RMSNorm":
                sub.weight.zero_()  # Gemma scales by (1 + w)
    D = m.hidden_size
    emb = m.lm.model.embed_tokens.weight
    emb.copy_(torch.randn(emb.shape, generator=g) * D ** -0.5)
    pe = m.vision.embeddings.position_embedding.weight
    side = int(round(math.sqrt(pe.shape[0])))
    yy, xx = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    half = pe.shape[1] // 2
    # small beside the patch content (a ViT's learned position embeddings start at std 0.02):
    # at full scale the code swamps the pixels, and every image looks alike to the decoder
    pe.copy_(torch.cat([fourier_code(yy.flatten() + 0.5, half), fourier_code(xx.flatten() + 0.5, pe.shape[1] - half)], 1)
             * PE_SCALE)
    # <loc> bin v covers [v, v+1) / 1024 of the image side: its centre in patch units. y and x
    # share the tokens, so a row holds the code twice (a linear map reads either ViT half).
    loc = (torch.arange(LOC_COUNT, dtype=torch.float64) + 0.5) / LOC_COUNT * side
    rows = torch.cat([fourier_code(loc, D // 2), fourier_code(loc, D - D // 2)], 1) * (D ** -0.5) * 2
    emb[m.ids.loc0:m.ids.loc0 + LOC_COUNT] = rows
    if not m.tied_head:
        m.lm.lm_head.weight.copy_(emb)


# --- LoRA ------------------------------------------------------------------------------------
class LoRALinear(nn.Module):
    """y = base(x) + (x A^T B^T) * alpha/r, A ~ N(0, 1/r), B = 0 (so training starts at the base)."""

    def __init__(self, base: nn.Linear, r: int, alpha: float, g: torch.Generator) -> None:
        super().__init__()
        self.base, self.scale = base, alpha / r
        self.lora_A = nn.Parameter(torch.randn(r, base.in_features, generator=g) / r)
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, r))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + (x @ self.lora_A.t().to(x.dtype)) @ self.lora_B.t().to(x.dtype) * self.scale

    def merged(self) -> nn.Linear:
        with torch.no_grad():
            self.base.weight += (self.lora_B @ self.lora_A) * self.scale
        return self.base


LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


def add_lora(m: VCoTModel, r: int, alpha: float, seed: int) -> list[nn.Parameter]:
    g = torch.Generator().manual_seed(seed + 1)
    params = []
    for layer in m.lm.model.layers:
        for parent in (layer.self_attn, layer.mlp):
            for name in LORA_TARGETS:
                base = getattr(parent, name, None)
                if isinstance(base, nn.Linear):
                    lo = LoRALinear(base, r, alpha, g)
                    setattr(parent, name, lo)
                    params += [lo.lora_A, lo.lora_B]
    return params


def merge_lora(m: VCoTModel) -> None:
    for layer in m.lm.model.layers:
        for parent in (layer.self_attn, layer.mlp):
            for name in LORA_TARGETS:
                sub = getattr(parent, name, None)
                if isinstance(sub, LoRALinear):
                    setattr(parent, name, sub.merged())


def named_params(m: VCoTModel) -> dict[str, nn.Parameter]:
    out = {}
    for prefix, mod in (("vision.", m.vision), ("projector.", m.projector), ("lm.", m.lm), ("head.", m.action_head)):
        if mod is not None:
            out.update({prefix + k: p for k, p in mod.named_parameters()})
    return out


def trainable_parts(m: VCoTModel, parts: tuple[str, ...], lora: bool) -> dict[str, list[nn.Parameter]]:
    lm = m.lm.model
    groups = {
        "vision": list(m.vision.parameters()),
        "projector": list(m.projector.parameters()),
        "embeddings": [lm.embed_tokens.weight] + ([] if m.tied_head else [m.lm.lm_head.weight]),
        "lm": [p for n, p in lm.named_parameters() if not n.startswith("embed_tokens.")],
        "head": list(m.action_head.parameters()) if m.action_head is not None else [],
    }
    if lora:
        groups["lm"] = [p for n, p in lm.named_parameters() if "lora_" in n]
    return {k: groups[k] for k in parts}


# --- The forward pass and the loss (training doc §2) -----------------------------------------
def loc_gaussian(bins: torch.Tensor, sigma: float) -> torch.Tensor:
    """A normalised Gaussian over the `<loc>` bins around each of `bins` ([N] -> [N, LOC_COUNT])."""
    grid = torch.arange(LOC_COUNT, device=bins.device, dtype=torch.float32)
    g = torch.exp(-0.5 * ((grid[None] - bins[:, None].float()) / sigma) ** 2)
    return g / g.sum(1, keepdim=True)


def softcapped(m: VCoTModel, logits: torch.Tensor) -> torch.Tensor:
    """Gemma2's final logit soft-cap, where the config has one."""
    return torch.tanh(logits / m.final_softcap) * m.final_softcap if m.final_softcap else logits


def soft_loc_targets(m: VCoTModel, target: torch.Tensor, n_classes: int, sigma: float) -> torch.Tensor | None:
    """--loc-sigma: a Gaussian over neighbouring `<loc>` bins instead of a one-hot target for the
    `<loc>` labels (not the official recipe: it tells a small model from scratch that bin 500 is
    nearly right for 502). Other labels (`<eos>`) stay one-hot."""
    if sigma <= 0:
        return None
    n = target - m.ids.loc0
    is_loc = (n >= 0) & (n < LOC_COUNT)
    dist = torch.zeros(target.shape[0], n_classes, device=target.device)
    dist[:, m.ids.loc0:m.ids.loc0 + LOC_COUNT] = loc_gaussian(n, sigma)
    dist[~is_loc] = F.one_hot(target[~is_loc], n_classes).float()
    return dist


class ObjectnessProbe(nn.Module):
    """--aux-objectness: a training-only linear probe on the decoder's output at W's image
    tokens, trained to say which patches hold the named object (BCE). Not the official recipe
    and not saved: the released model's image tokens already see the prompt (prefix-LM mask),
    and a from-scratch model learns to mark the named object's patches far sooner with this
    dense signal than from the 4 `<loc>` tokens alone (which first settle on the box prior)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.linear = nn.Linear(hidden, 1)

    def loss(self, m: VCoTModel, hidden: torch.Tensor, ids: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        slots = ids == m.ids.image
        # only each sample's first image's slots (W; a grasp sample's crop follows)
        first = slots & (slots.long().cumsum(1) <= m.image_tokens)
        logit = self.linear(hidden[first].float()).squeeze(-1)
        return F.binary_cross_entropy_with_logits(logit, target.to(logit.device))


def grasp_loc_loss(m: VCoTModel, action_hidden: torch.Tensor, target: torch.Tensor, sigma: float) -> torch.Tensor:
    """--aux-grasp-loc: a training-only CE that reads the first four `<action>` tokens' hidden
    states through the tied `<loc>` rows, against the grasp's x, y, w, h as `<loc>` bins. Not
    the official recipe and not saved. A from-scratch model learns to point `<loc>` tokens at
    the named object (detect) long before its MLP head learns to regress W-frame coordinates
    from the same attention; this lends the grasp tokens detect's read-out, and the MLP head
    then only has to turn a position code into a number."""
    h = action_hidden.reshape(target.shape[0], NUM_ACTION_TOKENS, -1)[:, :4]
    rows = m.lm.lm_head.weight[m.ids.loc0:m.ids.loc0 + LOC_COUNT]
    logits = softcapped(m, (h.float() @ rows.float().T).reshape(-1, LOC_COUNT))
    bins = (target[:, :4].clamp(0, 1) * (LOC_COUNT - 1)).long().reshape(-1)  # train_data._loc's bins
    return F.cross_entropy(logits, loc_gaussian(bins, sigma) if sigma > 0 else bins)


def forward_loss(m: VCoTModel, batch: dict[str, torch.Tensor], device: torch.device, train_vision: bool,
                 autocast: bool, loc_sigma: float = 0.0, probe: ObjectnessProbe | None = None,
                 aux_weight: float = 0.0, grasp_loc_weight: float = 0.0,
                 angle_weight: float = 0.1) -> tuple[torch.Tensor, dict[str, float]]:
    b = {k: v.to(device) for k, v in batch.items()}
    ids = b["ids"]
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
        with torch.set_grad_enabled(train_vision and torch.is_grad_enabled()):
            feats = m.vision(b["pixels"]).last_hidden_state
        feats = m.projector(feats) / (m.hidden_size ** 0.5)  # §6.2 step 2
        emb = F.embedding(ids, m.lm.model.embed_tokens.weight)
        slots = (ids == m.ids.image).unsqueeze(-1)
        if int(slots.sum()) != feats.shape[0] * m.image_tokens:
            raise ValueError("image slots and image features disagree")
        emb = emb.masked_scatter(slots, feats.to(emb.dtype).reshape(-1, feats.shape[-1]))
        h = emb * (m.hidden_size ** 0.5)
        mask = {lt: b["bias"].to(h.dtype) for lt in set(m.lm.config.layer_types)}
        hidden = m.lm.model(inputs_embeds=h, position_ids=b["positions"], attention_mask=mask,
                            use_cache=False).last_hidden_state
    labels = b["labels"]
    sel = labels[:, 1:] != IGNORE  # position t predicts label t+1
    logits = softcapped(m, m.lm.lm_head(hidden[:, :-1][sel]).float())
    tgt_ids = labels[:, 1:][sel]
    tok = F.cross_entropy(logits, tgt_ids)
    parts = {"tok": float(tok.detach())}
    soft = soft_loc_targets(m, tgt_ids, logits.shape[-1], loc_sigma)
    if soft is not None:  # trained on the smoothed target; "tok" still reports the one-hot CE
        tok = F.cross_entropy(logits, soft)
    loss = tok
    if m.action_head is not None and b["actions"].shape[0]:
        act_hidden = hidden[ids == m.ids.action]
        a = m.action_head(act_hidden.float()).reshape(b["actions"].shape[0], -1)
        tgt = b["actions"]
        l1 = F.l1_loss(a[:, :4], tgt[:, :4])
        ang = F.cross_entropy(a[:, 4:4 + ANGLE_BINS], tgt[:, 4].long())
        loss = loss + l1 + angle_weight * ang
        parts.update(l1=float(l1.detach()), ang=float(ang.detach()))
        if grasp_loc_weight > 0:
            gl = grasp_loc_loss(m, act_hidden, tgt, loc_sigma)
            loss = loss + grasp_loc_weight * gl
            parts["gloc"] = float(gl.detach())
    if probe is not None and aux_weight > 0:
        obj = probe.loss(m, hidden, ids, b["objectness"])
        loss = loss + aux_weight * obj
        parts["obj"] = float(obj.detach())
    parts["loss"] = float(loss.detach())
    return loss, parts


def lr_at(step: int, total: int, base: float, warmup: float, schedule: str, warmup_steps: int | None = None) -> float:
    w = max(1, warmup_steps if warmup_steps is not None else int(round(total * warmup)))
    if step < w:
        return base * (step + 1) / w
    if schedule == "constant":
        return base
    return base * 0.5 * (1 + math.cos(math.pi * (step - w) / max(1, total - w)))


def order(n: int, seed: int, epoch: int) -> list[int]:
    idx = list(range(n))
    random.Random(seed * 1000003 + epoch).shuffle(idx)
    return idx


def epoch_batches(kinds: list[str], batch: int, seed: int, epoch: int, by_kind: bool) -> list[list[int]]:
    """One epoch's batches of sample indices: the seeded order cut into full batches, or with
    --batch-by-kind, batches_by_kind."""
    if by_kind:
        return batches_by_kind(kinds, batch, seed, epoch)
    idx = order(len(kinds), seed, epoch)
    return [idx[j * batch:(j + 1) * batch] for j in range(max(1, len(kinds) // batch))]


def batches_by_kind(kinds: list[str], batch: int, seed: int, epoch: int) -> list[list[int]]:
    """--batch-by-kind: the epoch's shuffled order cut into batches of one sample kind, the batches
    then shuffled. A detect sample (one image, ~270 tokens) padded beside a grasp sample (two
    images, ~540) costs as much as a grasp sample; alone they cost about a quarter (attention is
    quadratic). Every sample still appears once per epoch (a kind's last partial batch included)."""
    idx = order(len(kinds), seed, epoch)
    out: list[list[int]] = []
    for kind in sorted(set(kinds)):
        mine = [i for i in idx if kinds[i] == kind]
        out += [mine[j:j + batch] for j in range(0, len(mine), batch)]
    random.Random(seed * 1000003 + epoch + 7919).shuffle(out)
    return out


@torch.no_grad()
def held_out_loss(m: VCoTModel, val: SampleSet, batch: int, device, train_vision: bool, autocast: bool,
                  loc_sigma: float = 0.0, grasp_loc_weight: float = 0.0) -> dict:
    tot: dict[str, float] = {}
    n = 0
    for i in range(0, len(val), batch):
        samples = [val.get(k) for k in range(i, min(len(val), i + batch))]
        _, p = forward_loss(m, collate(samples, m.ids.pad), device, False, autocast, loc_sigma,
                            grasp_loc_weight=grasp_loc_weight)
        for k, v in p.items():
            tot[k] = tot.get(k, 0.0) + v * len(samples)
        n += len(samples)
    return {f"val_{k}": v / n for k, v in tot.items()}


def save(m: VCoTModel, out: Path, base_config: dict, tok_json: Path, meta: dict, lora: bool) -> None:
    """Merged weights in the released layout. With LoRA the live model keeps its adapters."""
    w = state_weights(m)
    if lora:  # merge into a copy: W + B A * scale under the plain key names
        merged = {}
        for k, v in w.items():
            if ".lora_" in k:
                continue
            stem = k.replace(".base.", ".")
            if ".base." in k and k.endswith(".weight"):
                a, b_ = w[k.replace(".base.weight", ".lora_A")], w[k.replace(".base.weight", ".lora_B")]
                scale = next(s.scale for s in m.lm.modules() if isinstance(s, LoRALinear))
                v = v + (b_ @ a) * scale
            merged[stem] = v
        w = merged
    cfg = dict(base_config)
    cfg.pop("graspd_random_checkpoint", None)
    cfg["graspd_training"] = meta
    write_checkpoint_folder(out, cfg, tok_json, w)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", required=True, help="checkpoint folder to fine-tune, or preset:NAME to start from scratch")
    ap.add_argument("--data", action="append", required=True,
                    help="labels.jsonl folder | Grasp-Anything folder[:split.csv] | CVAT .xml (repeatable)")
    ap.add_argument("--val-data", action="append", help="held-out data (default: --val-fraction of --data's images)")
    ap.add_argument("--val-fraction", type=float, default=0.05)
    ap.add_argument("--images", type=Path, help="folder of the CVAT XML's images (default: beside the XML)")
    ap.add_argument("--roi", default="top_left", help="the cell's geometry.roi for CVAT frames: top_left | centred | x,y,side")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--head", choices=["mlp", "lm"],
                    help="a from-scratch preset's head (default mlp); fine-tuning reads it from the checkpoint")
    ap.add_argument("--train", default=",".join(OFFICIAL_PARTS), help=f"comma list of {PARTS} or 'all'")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--grad-accum", type=int, default=1)
    ap.add_argument("--lr", type=float, default=2e-5)
    ap.add_argument("--schedule", choices=["cosine", "constant"], default="cosine")
    ap.add_argument("--warmup", type=float, default=0.03)
    ap.add_argument("--warmup-steps", type=int, help="warm-up length in steps (overrides --warmup); with "
                    "--schedule constant, checkpoint-N of a longer run is then exactly a run of --steps N")
    ap.add_argument("--weight-decay", type=float, default=0.0)
    ap.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip (0: off)")
    ap.add_argument("--bbox-ratio", type=float, default=0.5)
    ap.add_argument("--batch-by-kind", action="store_true",
                    help="batches of one sample kind (detect or grasp): the same samples, less padding")
    ap.add_argument("--grasp-target", choices=["first", "central"], default="first",
                    help="which labelled grasp is the regression target: row 0 (official) or the one nearest the box centre")
    ap.add_argument("--loc-sigma", type=float, default=0.0,
                    help="Gaussian-smoothed <loc> targets, in bins (0: one-hot, the official recipe)")
    ap.add_argument("--absent-ratio", type=float, default=0.0, metavar="R",
                    help="per object, with probability R, one more detect sample naming an object that is "
                         "not in its image, answered by <eos> (train_data.AbsentNames; not the official "
                         "recipe; the held-out set has none, so its CE stays comparable)")
    ap.add_argument("--absent-names", choices=["any", "lookalike"], default="any",
                    help="which absent names: any (an absent kind, or a present kind in an absent colour) "
                         "or lookalike (an absent kind that looks like the object's own, in its colour or "
                         "bare: train_data.AbsentNames.lookalike)")
    ap.add_argument("--aux-objectness", type=float, default=0.0, metavar="W",
                    help="weight of a training-only objectness loss on W's image tokens (0: off, the "
                         "official recipe; see ObjectnessProbe)")
    ap.add_argument("--aux-grasp-loc", type=float, default=0.0, metavar="W",
                    help="weight of a training-only <loc> CE on the grasp tokens' x, y, w, h (0: off, the "
                         "official recipe; see grasp_loc_loss)")
    ap.add_argument("--angle-weight", type=float, default=0.1,
                    help="weight of the 18-bin angle CE (0.1: the official recipe)")
    ap.add_argument("--mask", choices=["prefix_bidirectional", "causal"],
                    help="default: the mask the --init checkpoint was trained with (config.json "
                         "graspd_training.mask), else prefix_bidirectional")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None, help="bf16 autocast (default: on CUDA)")
    ap.add_argument("--grad-checkpointing", action="store_true")
    ap.add_argument("--lora", type=int, default=0, metavar="R", help="train rank-R LoRA adapters instead of the whole LM")
    ap.add_argument("--lora-alpha", type=float, default=16.0)
    ap.add_argument("--image-cache", type=int, default=4096,
                    help="working images kept decoded in memory (about 0.67 MB each: W and its 224-px resize as bytes)")
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--eval-every", type=int, default=200)
    ap.add_argument("--save-every", type=int, default=0)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--resume", type=Path, help="a checkpoint-N folder of this run")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    run(args, argv if argv is not None else sys.argv[1:])


def resolve_from_init(args: argparse.Namespace, scratch: bool) -> None:
    """--head and --mask: a from-scratch preset takes them as given (mlp, prefix_bidirectional by
    default); a checkpoint already says what it is (its head in arch_config or its weights, its mask
    in graspd_training), so a flag may only repeat that, and one that contradicts it is refused in
    one line that names the fix."""
    if scratch:
        args.head = args.head or "mlp"
        args.mask = args.mask or "prefix_bidirectional"
        return
    init = Path(args.init)
    try:
        config = json.loads((init / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"train: --init {init}: no readable config.json ({e})") from None
    try:
        head = checkpoint_head(init, config)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"train: --init {init}: {e}") from None
    if args.head not in (None, head):
        raise SystemExit(f"train: --head {args.head}: {init} has the {head.upper()} head "
                         f"({describe_head(config, head)}); drop --head (fine-tuning keeps the checkpoint's head)")
    trained = (config.get("graspd_training") or {}).get("mask")
    if args.mask is not None and trained is not None and args.mask != trained:
        raise SystemExit(f"train: --mask {args.mask}: {init} was trained with the {trained} mask "
                         f"(config.json graspd_training.mask); drop --mask to fine-tune with it")
    args.head, args.mask = head, args.mask or trained or "prefix_bidirectional"
    log(f"fine-tuning {init}: head {head}, mask {args.mask} (read from the checkpoint)")


def describe_head(config: dict, head: str) -> str:
    name = (config.get("arch_config") or {}).get("action_head")
    return f"config.json arch_config.action_head = {name!r}" if name else f"its weights {'have' if head == 'mlp' else 'lack'} action_head.*"


def run(args: argparse.Namespace, argv: list[str]) -> Path:
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device")
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    autocast = args.bf16 if args.bf16 is not None else device.type == "cuda"
    parts = PARTS if args.train == "all" else tuple(p.strip() for p in args.train.split(",") if p.strip())
    bad = [p for p in parts if p not in PARTS]
    if bad:
        raise SystemExit(f"--train: unknown part(s) {bad}; choose from {PARTS} or 'all'")
    state = torch.load(args.resume / "trainer_state.pt", weights_only=False) if args.resume else None

    scratch = args.init.startswith("preset:")
    resolve_from_init(args, scratch)
    tmp = Path(tempfile.mkdtemp(prefix="graspd-train-"))
    try:
        if state is not None and not args.lora:
            init = args.resume  # the weights at step N; the optimizer state follows below
        elif state is not None:
            init = Path(state["init"]) if not state["scratch"] else init_from_preset(args.init[7:], args.head, args.seed, tmp)
        else:
            init = init_from_preset(args.init[7:], args.head, args.seed, tmp) if scratch else Path(args.init)
        m = load_checkpoint(init, torch.float32, args.head, None, attention="sdpa")
        if scratch and state is None:
            if "vision" not in parts:
                log("warning: a from-scratch preset with a frozen SigLIP cannot learn to see; use --train all")
            reinit(m, args.seed)
        config = json.loads((init / "config.json").read_text())
        tok_json = init / "tokenizer.json"
        (args.out).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tok_json, args.out / "tokenizer.json")
    finally:
        pass
    tok_json = args.out / "tokenizer.json"
    shutil.rmtree(tmp, ignore_errors=True)

    lora_params = add_lora(m, args.lora, args.lora_alpha, args.seed) if args.lora else []
    if state is not None and args.lora:  # the base is the init checkpoint; the trained tensors come back
        own = named_params(m)
        for k, v in state["trainable"].items():
            own[k].data.copy_(v)
    groups = trainable_parts(m, parts, bool(args.lora))
    params: list[nn.Parameter] = []
    seen: set[int] = set()
    for ps in groups.values():
        for p in ps:
            if id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    for mod in (m.vision, m.projector, m.lm, m.action_head):
        if mod is not None:
            mod.requires_grad_(False)
            mod.train()
    for p in params:
        p.requires_grad_(True)
    if args.grad_checkpointing:
        m.lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        m.vision.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    for mod in (m.vision, m.projector, m.lm, m.action_head):
        if mod is not None:
            mod.to(device)
    n_train = sum(p.numel() for p in params)
    n_all = sum(p.numel() for mod in (m.vision, m.projector, m.lm, m.action_head) if mod is not None
                for p in mod.parameters())
    log(f"trainable: {'+'.join(parts)}{f' (LoRA r={args.lora})' if args.lora else ''}: "
        f"{n_train:,} of {n_all:,} parameters")

    targets = [t for spec in args.data for t in read_any(spec, args.roi, args.images)]
    if args.val_data:
        train_t, val_t = targets, [t for spec in args.val_data for t in read_any(spec, args.roi, args.images)]
    else:
        train_t, val_t = split_by_image(targets, args.val_fraction, args.seed)
    train = SampleSet.make(train_t, m.tokenizer, m.ids, m.head, args.bbox_ratio, args.seed, args.grasp_target,
                           m.image_tokens, absent_ratio=args.absent_ratio, absent_names=args.absent_names)
    if args.absent_ratio > 0 and not train.absent:
        sys.exit("train: --absent-ratio needs labels with each object's kind and colour (graspd's labels.jsonl)")
    val = SampleSet.make(val_t, m.tokenizer, m.ids, m.head, args.bbox_ratio, args.seed + 1,
                         args.grasp_target, m.image_tokens) if val_t else None
    train.cache_limit = args.image_cache
    log(f"data: {len(train_t)} objects -> {len(train)} samples ({len(train.absent)} of absent objects); "
        f"held out: {len(val_t)} objects")

    probe = None
    if args.aux_objectness > 0:
        probe = ObjectnessProbe(m.hidden_size).to(device)
        g = torch.Generator().manual_seed(args.seed + 2)
        with torch.no_grad():
            probe.linear.weight.copy_(torch.randn(probe.linear.weight.shape, generator=g) * m.hidden_size ** -0.5)
            probe.linear.bias.zero_()
        if state is not None and state.get("probe") is not None:
            probe.load_state_dict(state["probe"])
        params = params + list(probe.parameters())
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay, betas=(0.9, 0.999), eps=1e-8)
    step = 0
    log_path = args.out / "train_log.jsonl"
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        step = state["step"]
        torch.set_rng_state(state["torch_rng"])
        shutil.copyfile(args.resume / "train_log.jsonl", log_path)
    else:
        log_path.write_text("")
    train_vision = "vision" in parts
    meta = {
        "mask": args.mask, "attn_softcap": None, "attention": "sdpa", "head": m.head,
        "recipe": "VCoT-Grasp official: detect+grasp single-turn samples, token CE + L1(xywh) + 0.1 CE(18 bins)",
        "init": args.init, "data": args.data, "trained_parts": list(parts), "lora_rank": args.lora,
        "steps": args.steps, "batch": args.batch, "grad_accum": args.grad_accum, "lr": args.lr,
        "schedule": args.schedule, "warmup": args.warmup, "warmup_steps": args.warmup_steps, "bbox_ratio": args.bbox_ratio, "batch_by_kind": args.batch_by_kind, "seed": args.seed,
        "grasp_target": args.grasp_target, "loc_sigma": args.loc_sigma, "aux_objectness": args.aux_objectness,
        "absent_ratio": args.absent_ratio, "absent_names": args.absent_names, "aux_grasp_loc": args.aux_grasp_loc, "angle_weight": args.angle_weight,
        "threads": args.threads, "device": args.device, "bf16": autocast,
        "command": "models/train.py " + " ".join(argv),
    }
    if args.mask != "prefix_bidirectional":
        # the batch builder always makes the prefix-LM mask; causal = a prefix of length 0
        log("note: --mask causal trains causally over the whole sequence (the official FA2 run)")

    kinds = [kind for _, kind in train.items]
    # the current epoch's batches, made once per epoch (every epoch has as many)
    batches = (0, epoch_batches(kinds, args.batch, args.seed, 0, args.batch_by_kind))
    per_epoch = len(batches[1])
    ema: dict[str, float] = {}
    t0 = time.time()
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=args.steps, initial=step, dynamic_ncols=True, file=sys.stderr)
    while step < args.steps:
        lr = lr_at(step, args.steps, args.lr, args.warmup, args.schedule, args.warmup_steps)
        for gp in opt.param_groups:
            gp["lr"] = lr
        opt.zero_grad(set_to_none=True)
        agg: dict[str, float] = {}
        for micro in range(args.grad_accum):
            k = step * args.grad_accum + micro
            epoch, pos = divmod(k, per_epoch)
            if batches[0] != epoch:
                batches = (epoch, epoch_batches(kinds, args.batch, args.seed, epoch, args.batch_by_kind))
            idx = batches[1][pos]
            samples = [train.get(i) for i in idx]
            if args.mask == "causal":
                for s in samples:
                    s.prefix_len = 0
            loss, p = forward_loss(m, collate(samples, m.ids.pad), device, train_vision, autocast, args.loc_sigma,
                                   probe, args.aux_objectness, args.aux_grasp_loc, args.angle_weight)
            (loss / args.grad_accum).backward()
            for kk, v in p.items():
                agg[kk] = agg.get(kk, 0.0) + v / args.grad_accum
        if args.clip > 0:
            agg["gnorm"] = float(torch.nn.utils.clip_grad_norm_(params, args.clip))
        opt.step()
        step += 1
        for kk, v in agg.items():
            ema[kk] = v if kk not in ema else 0.95 * ema[kk] + 0.05 * v
        rec = {"step": step, "lr": lr, **{k: round(v, 5) for k, v in agg.items()}}
        if val is not None and (step % args.eval_every == 0 or step == args.steps):
            for mod in (m.vision, m.lm, m.action_head):
                if mod is not None:  # the LM head variant has no action head
                    mod.eval()
            rec.update({k: round(v, 5) for k, v in held_out_loss(m, val, args.batch, device, train_vision, autocast, args.loc_sigma,
                                                             args.aux_grasp_loc).items()})
            for mod in (m.vision, m.lm, m.action_head):
                if mod is not None:
                    mod.train()
            log(f"step {step}: held-out " + " ".join(f"{k[4:]}={v:.4f}" for k, v in rec.items() if k.startswith("val_")))
        rec["elapsed_s"] = round(time.time() - t0, 1)
        if step % args.log_every == 0 or "val_loss" in rec or step == args.steps:
            with open(log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k: f"{ema[k]:.3f}" for k in ("loss", "tok", "l1", "ang") if k in ema}, refresh=False)
        if args.save_every and step % args.save_every == 0 and step < args.steps:
            ck = args.out / f"checkpoint-{step}"
            save(m, ck, config, tok_json, {**meta, "completed_steps": step}, bool(args.lora))
            shutil.copyfile(log_path, ck / "train_log.jsonl")
            torch.save({"step": step, "optimizer": opt.state_dict(), "torch_rng": torch.get_rng_state(),
                        "probe": probe.state_dict() if probe is not None else None,
                        "init": str(Path(args.init).resolve()) if not scratch else args.init, "scratch": scratch,
                        "trainable": {n: p.detach().cpu().clone() for n, p in named_params(m).items()
                                      if p.requires_grad} if args.lora else {}},
                       ck / "trainer_state.pt")
    if bar is not None:
        bar.close()
    meta.update(completed_steps=step, wall_s=round(time.time() - t0, 1),
                final={k: round(v, 5) for k, v in ema.items()})
    for mod in (m.vision, m.projector, m.lm, m.action_head):
        if mod is not None:
            mod.to("cpu").eval()
    save(m, args.out, config, tok_json, meta, bool(args.lora))
    log(f"wrote {args.out} after {step} steps in {meta['wall_s']:.0f} s")
    return args.out


if __name__ == "__main__":
    main()
