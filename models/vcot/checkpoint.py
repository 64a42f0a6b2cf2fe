#!/usr/bin/env python3
"""Write a random-weight VCoT-Grasp checkpoint folder, by default exactly as the official code's
`save_pretrained` writes one.

The released weights (zhanghr2001/VCoT-Grasp, 3B) cannot be downloaded here, so tests and benchmarks
run on random checkpoints of the same architecture. Everything downstream (reference.py, export.py,
the Rust runtime) must not be able to tell them apart from the real thing by layout.

Official layout (the default, `--layout official`; spec §11):
* config.json: `model_type` `vcot_grasp`, `architectures` [VCoTGraspForConditionalGeneration],
  nested `arch_config` (`model_type` vcot_grasp_architecture, `use_bbox`, `action_head` MLP |
  LM_pretrained | LM_new), `text_config`, `vision_config`, the token ids; generation_config.json.
* model.safetensors, or shards + model.safetensors.index.json (`--shard-mb`), `--dtype bf16` as
  released, under the real key names (spec §6.1): `image_encoder.vision_model.*`,
  `image_projector.linear.*`, `language_model.model.*`, `action_head.model.*` (MLP head only), and
  NO `language_model.lm_head.weight` (tied to the embedding).
* NO tokenizer in the folder: a PaliGemma2-shaped tokenizer (without `<action>`, which the official
  processor adds at run time) goes to a separate folder (`--tokenizer-out`, default OUT-tokenizer).
* `--lora-out DIR`: a PEFT LoRA adapter over this checkpoint (adapter_config.json +
  adapter_model.safetensors in PEFT's key names, the action head as modules_to_save).

`--layout graspd` writes graspd's older layout (model_type paligemma, tokenizer.json with
`<action>` inside the folder, untied head); the Rust fixtures use it.

Differences from the real checkpoint, on purpose:
* "Demo-friendly" weights (on by default): the `<loc>` (and `<pos>`) rows of the LM head are scaled
  up so those tokens tend to win greedy decoding, and the action head's fc2 is set so its outputs
  sit near 0.25 +- 0.08 (x, y, w, h land in ~40-170 px of 416). The head applies ONE set of weights
  to all 22 positions, so per-index ranges (x, y vs w, h) cannot be set honestly; all 22 share it.
  These are properties of random weights, not of VCoT: a random checkpoint's boxes mean nothing.
* With random TIED embeddings greedy decoding mostly repeats the last input token, so a tied
  checkpoint's boxes are usually invalid (parity tests still hold). `--untied-head` writes
  `language_model.lm_head.weight` (random, separate) for checkpoints whose queries should decode
  (`--require-valid`, the fixtures); the loader ties the head only when the key is absent.
* `--require-valid IMAGE OBJECT` tries seeds from --seed upwards until the reference pipeline
  decodes a valid box and an in-image grasp on that image, and prints the seed it used.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import save_file
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers

from .common import ACTION_TOKEN, LOC_COUNT, POS_COUNT, POS_TOKENS, WORKING_SIZE, ActionHead, log

# Words the prompts and the synthetic scenes use, so they tokenize into few pieces.
OBJECT_NAMES = [
    "apple", "banana", "orange", "lemon", "carrot", "cup", "mug", "bottle", "bowl", "plate", "knife",
    "fork", "spoon", "scissors", "phone", "remote", "book", "toy", "ball", "box", "can", "jar", "pen",
    "pencil", "marker", "glasses", "watch", "wallet", "key", "brush", "toothbrush", "hammer",
    "screwdriver", "wrench", "pliers", "cutting board", "teddy bear", "sponge", "towel", "hat", "shoe",
    "bag", "laptop", "mouse", "keyboard", "camera", "cube", "cylinder", "block", "red cup", "blue box",
    "green ball", "yellow banana", "tape", "stapler", "tray", "vase", "candle", "clock", "lamp",
]
CORPUS_WORDS = (
    "detect grasp the a an of on in and with to is it this that table object left right top bottom "
    "red green blue yellow black white small large round square wooden metal plastic glass picture "
    "there are some near next beside front behind robot gripper hand pick up put place scene image "
    "photo kitchen desk floor shelf"
)


@dataclass(frozen=True)
class Preset:
    """Sizes of one checkpoint preset. Only the geometry that must match PaliGemma is fixed."""

    base_vocab: int  # ids [0, base_vocab) are the "Gemma" text vocabulary; <loc0000> = base_vocab
    newline_id: int | None  # where "\n" goes (None: right after the specials)
    vision_hidden: int
    vision_inter: int
    vision_layers: int
    vision_heads: int
    text_hidden: int
    text_inter: int
    text_layers: int
    text_heads: int
    text_kv_heads: int
    head_dim: int
    vocab_pad_multiple: int
    head_hidden: int = 256  # action head width (spec §4.2: 256, as in the real head)
    patch_size: int = 14  # SigLIP's; a larger patch on the same 224 px gives fewer image tokens

    @property
    def image_tokens(self) -> int:
        return (224 // self.patch_size) ** 2


PRESETS = {
    # A few MB. "\n" deliberately NOT at 108, so a runtime that hard-codes Gemma ids fails its tests.
    "tiny": Preset(base_vocab=1024, newline_id=None, vision_hidden=32, vision_inter=64, vision_layers=2,
                   vision_heads=2, text_hidden=64, text_inter=128, text_layers=2, text_heads=4,
                   text_kv_heads=2, head_dim=16, vocab_pad_multiple=64, head_hidden=64),
    # Real token ids and vocabulary size (257216 rows), tens of millions of parameters (mostly the
    # 257216 x 128 embedding and the untied LM head): for benchmarks of the real I/O sizes.
    "small": Preset(base_vocab=256000, newline_id=108, vision_hidden=192, vision_inter=768, vision_layers=4,
                    vision_heads=3, text_hidden=128, text_inter=512, text_layers=4, text_heads=4,
                    text_kv_heads=2, head_dim=32, vocab_pad_multiple=64),
    # The released PaliGemma2-3B-224's layer shapes (SigLIP So400m 1152/4304/16 heads, Gemma2-2B
    # 2304/9216, 8 heads over 4 KV heads of 256) with ONE layer of each and the real vocabulary:
    # ~1.2 B parameters (mostly the 257216 x 2304 embedding and head), ~4.8 GB. Only for
    # benchmarks: where the compute goes per layer is the real model's, unlike `small`.
    "layer3b": Preset(base_vocab=256000, newline_id=108, vision_hidden=1152, vision_inter=4304, vision_layers=1,
                      vision_heads=16, text_hidden=2304, text_inter=9216, text_layers=1, text_heads=8,
                      text_kv_heads=4, head_dim=256, vocab_pad_multiple=64),
    # The same shapes with 4 layers of each (~1.5 B parameters, ~6.1 GB): the released model has
    # 27 + 26, so its layers outweigh the (screened) LM head far more than layer3b's single one.
    "depth4": Preset(base_vocab=256000, newline_id=108, vision_hidden=1152, vision_inter=4304, vision_layers=4,
                     vision_heads=16, text_hidden=2304, text_inter=9216, text_layers=4, text_heads=8,
                     text_kv_heads=4, head_dim=256, vocab_pad_multiple=64),
    # The released PaliGemma2-3B-224's full depth (27 SigLIP + 26 Gemma2 layers of the same shapes):
    # ~3.0 B parameters (3.6 B with --untied-head), ~6 GB in bf16. For GPU checks (vcot/gpu_check.py);
    # the fp32 draws alone take 12-15 GB of RAM (--dtype bf16 adds half again) and ~40 s of one core.
    "full3b": Preset(base_vocab=256000, newline_id=108, vision_hidden=1152, vision_inter=4304, vision_layers=27,
                     vision_heads=16, text_hidden=2304, text_inter=9216, text_layers=26, text_heads=8,
                     text_kv_heads=4, head_dim=256, vocab_pad_multiple=64),
}


def _train_pieces(vocab_size: int) -> tuple[list[str], list[tuple[str, str]]]:
    """Learn a small BPE over prompt-like text; returns (pieces in id order, merges).

    Metaspace splitting with prepend_scheme "never" makes every piece either start with "▁" or sit
    at the very start of the string, the way Gemma's SentencePiece (no dummy prefix) behaves.
    """
    lines = []
    for name in OBJECT_NAMES:
        lines += [f"detect {name}", f"grasp the {name}", f"a {name} on the table"]
    lines.append(CORPUS_WORDS)
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "▁")
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="never", split=True)
    alphabet = [chr(c) for c in range(32, 127) if chr(c) != " "] + ["▁"]
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, initial_alphabet=alphabet, special_tokens=[],
                                  show_progress=False, min_frequency=1)
    tok.train_from_iterator(lines * 3, trainer=trainer)
    model = json.loads(tok.to_str())["model"]
    pieces = sorted(model["vocab"], key=model["vocab"].get)
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in model["merges"]]
    return pieces, merges


def build_tokenizer(p: Preset, with_action: bool = True) -> Tokenizer:
    """A Gemma/PaliGemma-shaped tokenizer.json.

    Layout: <pad> 0, <eos> 1, <bos> 2, <unk> 3, "\\n", byte-fallback pieces <0x00>..<0xFF>, learned
    pieces, `<unusedN>` filler up to base_vocab, then <loc0000>..<loc1023>, <seg000>..<seg127>,
    <image>, <action> (spec §6.5). Normaliser replaces " " by "▁", no pre-tokenizer, BPE with byte
    fallback: the structure of GemmaTokenizerFast's tokenizer.json. `with_action=False`: PaliGemma2's
    own tokenizer, which ends at <image> (the official processor appends <action> at run time).
    """
    vocab: dict[str, int] = {}
    slots: list[str | None] = [None] * p.base_vocab
    for i, s in enumerate(["<pad>", "<eos>", "<bos>", "<unk>"]):
        slots[i] = s
    nl = p.newline_id if p.newline_id is not None else 4
    slots[nl] = "\n"
    nxt = 4

    def put(piece: str) -> None:
        nonlocal nxt
        while slots[nxt] is not None:
            nxt += 1
        slots[nxt] = piece

    if p.newline_id is not None:  # real layout: <unusedN> fill the gap before "\n" (Gemma has 4..107 reserved)
        for j in range(4, p.newline_id):
            slots[j] = f"<unused{j - 4}>"
    for b in range(256):
        put(f"<0x{b:02X}>")
    room = p.base_vocab - sum(s is not None for s in slots)
    pieces, merges = _train_pieces(min(700, room))
    for piece in pieces:
        if piece not in ("\n",):
            put(piece)
    filler = 0
    for j in range(p.base_vocab):
        if slots[j] is None:
            slots[j] = f"<unused_fill{filler}>"
            filler += 1
    for j, s in enumerate(slots):
        vocab[s] = j
    extra = [f"<loc{i:04d}>" for i in range(LOC_COUNT)] + [f"<seg{i:03d}>" for i in range(128)]
    extra += ["<image>"]
    for s in extra:
        vocab[s] = len(vocab)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.normalizer = normalizers.Replace(" ", "▁")
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse()])
    special = ["<pad>", "<eos>", "<bos>", "<unk>", "<image>"]
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in special])
    tok.add_tokens([AddedToken(s, special=False, normalized=False) for s in extra[:-1]])
    if with_action:  # graspd's layout: in the vocabulary, right after <image>
        tok.add_special_tokens([AddedToken(ACTION_TOKEN, special=True, normalized=False)])
    return tok


HEAD_NAMES = {"mlp": "MLP", "lm": "LM_pretrained", "lm_new": "LM_new"}  # graspd CLI -> official name


def _vocab_rows(n_ids: int, head: str, pad_multiple: int) -> int:
    """Embedding rows: the tokenizer's ids padded. LM_new's tokenizer ends with the 1024 <pos>
    tokens, and the official code resizes to exactly that many rows, padded to a multiple of 8
    (`resize_token_embeddings(257154 + 1024, pad_to_multiple_of=8)`)."""
    if head == "lm_new":
        return -(-n_ids // 8) * 8
    return -(-n_ids // pad_multiple) * pad_multiple


def make_config(p: Preset, head: str, tok: Tokenizer, seed: int, demo: bool, preset_name: str,
                layout: str = "official", tied: bool = True, dtype: str = "fp32") -> dict:
    """config.json. `tok` is the tokenizer the model runs with (with <action>), whatever is saved."""
    tid = tok.token_to_id
    n_tok = tok.get_vocab_size()
    vocab_rows = _vocab_rows(n_tok, head, p.vocab_pad_multiple)
    if head == "lm_new":
        n_tok -= POS_COUNT  # `_vocab_size` counts the ids before the <pos> tokens
    torch_dtype = {"fp32": "float32", "bf16": "bfloat16"}[dtype]
    text = {
        "model_type": "gemma2", "hidden_size": p.text_hidden, "intermediate_size": p.text_inter,
        "num_hidden_layers": p.text_layers, "num_attention_heads": p.text_heads,
        "num_key_value_heads": p.text_kv_heads, "head_dim": p.head_dim,
        "query_pre_attn_scalar": p.head_dim, "attn_logit_softcapping": 50.0,
        "final_logit_softcapping": 30.0, "hidden_activation": "gelu_pytorch_tanh",
        "sliding_window": 4096, "cache_implementation": "hybrid", "eos_token_id": [tid("<eos>")],
        "bos_token_id": tid("<bos>"), "pad_token_id": tid("<pad>"),
        "vocab_size": vocab_rows, "num_image_tokens": p.image_tokens, "rms_norm_eps": 1e-6,
        "rope_theta": 10000.0, "max_position_embeddings": 8192,
        "tie_word_embeddings": tied,
    }
    vision = {
        "model_type": "siglip_vision_model", "hidden_size": p.vision_hidden,
        "intermediate_size": p.vision_inter, "num_hidden_layers": p.vision_layers,
        "num_attention_heads": p.vision_heads, "patch_size": p.patch_size, "image_size": 224,
        "num_positions": p.image_tokens, "num_image_tokens": p.image_tokens, "projection_dim": p.text_hidden,
        "vision_use_head": False, "layer_norm_eps": 1e-6, "hidden_act": "gelu_pytorch_tanh",
    }
    ids = {"bos_token_id": tid("<bos>"), "eos_token_id": tid("<eos>"), "pad_token_id": tid("<pad>"),
           "image_token_index": tid("<image>"), "dummy_action_token_index": tid(ACTION_TOKEN)}
    note = {"graspd_random_checkpoint": {
        "preset": preset_name, "seed": seed, "demo_friendly": demo,
        "note": "RANDOM WEIGHTS for tests/benchmarks. Boxes and grasps are meaningless; demo_friendly "
                "only biases <loc> logits and the action-head output range.",
    }}
    if layout == "graspd":
        return {"model_type": "paligemma", "architectures": ["GraspLlmForConditionalGeneration"],
                "_vocab_size": n_tok, **ids, "projection_dim": p.text_hidden, "hidden_size": p.text_hidden,
                "torch_dtype": torch_dtype,
                "arch_config": {"use_bbox": True, "action_head": HEAD_NAMES[head]},
                "text_config": text, "vision_config": vision, **note}
    # What save_pretrained writes under transformers 4.48.3 (the official pin), key order aside:
    # the nested arch_config is a sub-config with its own model_type, and the sub-configs are
    # diff dicts, without the values that equal both the class default and the parent's default
    # sub-config (so the loader must fill them from the defaults, as from_pretrained does).
    text["torch_dtype"] = torch_dtype
    vision["torch_dtype"] = torch_dtype
    for sub, defaults in ((text, {"rms_norm_eps": 1e-6, "rope_theta": 10000.0, "max_position_embeddings": 8192,
                                  "head_dim": 256}),
                          (vision, {"image_size": 224, "layer_norm_eps": 1e-6, "hidden_act": "gelu_pytorch_tanh"})):
        for k, v in defaults.items():
            if sub.get(k) == v:
                del sub[k]
    return {"_vocab_size": n_tok, "architectures": ["VCoTGraspForConditionalGeneration"],
            "arch_config": {"action_head": HEAD_NAMES[head], "model_type": "vcot_grasp_architecture",
                            "use_bbox": True},
            **ids, "hidden_size": p.text_hidden, "model_type": "vcot_grasp", "projection_dim": p.text_hidden,
            "text_config": text, "torch_dtype": torch_dtype, "transformers_version": "4.48.3",
            "vision_config": vision, **note}


class _CastOnStore(dict):
    """A dict that stores each tensor in `dtype` as it is set: a bf16 3B checkpoint is drawn in
    6 GB, not drawn whole in fp32 (12 GB) and converted after (18 GB at the peak). Drawing stays
    in fp32, so the values are those of a conversion after the fact, bit for bit."""

    def __init__(self, dtype: torch.dtype) -> None:
        super().__init__()
        self.dtype = dtype

    def __setitem__(self, key: str, value: torch.Tensor) -> None:
        super().__setitem__(key, value.to(self.dtype))


def random_weights(p: Preset, config: dict, head: str, seed: int, demo: bool, tied: bool = False,
                   pos0: int | None = None, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """Unit-variance-preserving random weights under the released key names.

    Norm weights get small random offsets (not zeros/ones) so a runtime that skipped or misread a
    norm would fail parity instead of passing by accident. Decoder q/k projections are 3x the
    unit scale so that different images/objects give different tokens (a parity test where every
    query decodes the same ids would not catch a wrong prompt).
    """
    g = torch.Generator().manual_seed(seed)

    def normal(*shape: int, std: float) -> torch.Tensor:
        return torch.randn(*shape, generator=g) * std

    tc, vc = config["text_config"], config["vision_config"]
    D, Dv, V = tc["hidden_size"], vc["hidden_size"], tc["vocab_size"]
    # The official layout leaves out head_dim when it is the default 256 (the released shapes).
    hd, H, Hkv = tc.get("head_dim", p.head_dim), tc["num_attention_heads"], tc["num_key_value_heads"]
    F = tc["intermediate_size"]
    w: dict[str, torch.Tensor] = _CastOnStore(dtype)
    pv = "image_encoder.vision_model."
    ps = vc.get("patch_size", 14)
    w[pv + "embeddings.patch_embedding.weight"] = normal(Dv, 3, ps, ps, std=(3 * ps * ps) ** -0.5)
    w[pv + "embeddings.patch_embedding.bias"] = normal(Dv, std=0.02)
    w[pv + "embeddings.position_embedding.weight"] = normal(vc["num_positions"], Dv, std=0.5)
    for i in range(vc["num_hidden_layers"]):
        pre = f"{pv}encoder.layers.{i}."
        for ln in ("layer_norm1", "layer_norm2"):
            w[pre + ln + ".weight"] = 1 + normal(Dv, std=0.1)
            w[pre + ln + ".bias"] = normal(Dv, std=0.1)
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            w[f"{pre}self_attn.{proj}.weight"] = normal(Dv, Dv, std=Dv ** -0.5)
            w[f"{pre}self_attn.{proj}.bias"] = normal(Dv, std=0.02)
        w[pre + "mlp.fc1.weight"] = normal(vc["intermediate_size"], Dv, std=Dv ** -0.5)
        w[pre + "mlp.fc1.bias"] = normal(vc["intermediate_size"], std=0.02)
        w[pre + "mlp.fc2.weight"] = normal(Dv, vc["intermediate_size"], std=vc["intermediate_size"] ** -0.5)
        w[pre + "mlp.fc2.bias"] = normal(Dv, std=0.02)
    w[pv + "post_layernorm.weight"] = 1 + normal(Dv, std=0.1)
    w[pv + "post_layernorm.bias"] = normal(Dv, std=0.1)
    w["image_projector.linear.weight"] = normal(D, Dv, std=Dv ** -0.5)
    w["image_projector.linear.bias"] = normal(D, std=0.02)

    pl = "language_model.model."
    w[pl + "embed_tokens.weight"] = normal(V, D, std=D ** -0.5)  # x sqrt(D) in the model -> unit scale
    for i in range(tc["num_hidden_layers"]):
        pre = f"{pl}layers.{i}."
        # q/k x3: sharper attention, so the output depends on which image and object were given
        # (at unit scale attention is near-uniform over ~260 keys and every query decodes alike).
        w[pre + "self_attn.q_proj.weight"] = normal(H * hd, D, std=3 * D ** -0.5)
        w[pre + "self_attn.k_proj.weight"] = normal(Hkv * hd, D, std=3 * D ** -0.5)
        w[pre + "self_attn.v_proj.weight"] = normal(Hkv * hd, D, std=D ** -0.5)
        w[pre + "self_attn.o_proj.weight"] = normal(D, H * hd, std=(H * hd) ** -0.5)
        w[pre + "mlp.gate_proj.weight"] = normal(F, D, std=D ** -0.5)
        w[pre + "mlp.up_proj.weight"] = normal(F, D, std=D ** -0.5)
        w[pre + "mlp.down_proj.weight"] = normal(D, F, std=F ** -0.5)
        for ln in ("input_layernorm", "post_attention_layernorm", "pre_feedforward_layernorm",
                   "post_feedforward_layernorm"):
            w[pre + ln + ".weight"] = normal(D, std=0.1)  # Gemma RMSNorm scales by (1 + w)
    w[pl + "norm.weight"] = normal(D, std=0.1)
    lm_head = normal(V, D, std=D ** -0.5)  # drawn even when tied: the generator's stream stays the same
    out_rows = w[pl + "embed_tokens.weight"] if tied else lm_head
    if demo:
        # <loc> (and LM_new's <pos>) rows x4: their logits' spread grows 4x, so the best of them
        # beats every other token (tied: the embedding rows, which are the head's).
        out_rows[p.base_vocab:p.base_vocab + LOC_COUNT] *= 4.0
        if pos0 is not None:
            out_rows[pos0:pos0 + POS_COUNT] *= 4.0
    if not tied:
        w["language_model.lm_head.weight"] = lm_head
    del lm_head, out_rows  # the 3B head's fp32 draw is 2.4 GB

    if head == "mlp":
        ah = ActionHead(D, hidden_dim=p.head_hidden)
        for name, t in ah.state_dict().items():
            shape = tuple(t.shape)
            if "layer_norm" in name or name.startswith("model.mlp_resnet_blocks.0.ffn.0"):
                val = (1 + normal(*shape, std=0.1)) if name.endswith("weight") else normal(*shape, std=0.1)
            elif name.endswith("weight"):
                val = normal(*shape, std=shape[1] ** -0.5)
            else:
                val = normal(*shape, std=0.02)
            w["action_head." + name] = val
        if demo:
            # One scalar head for all 22 positions: outputs ~0.25 +- 0.08 (see module docstring).
            w["action_head.model.fc2.weight"] = normal(1, p.head_hidden, std=0.08 * p.head_hidden ** -0.5)
            w["action_head.model.fc2.bias"] = torch.tensor([0.25])
    return {k: v.contiguous() for k, v in w.items()}


def save_checkpoint(out: Path, config: dict, weights: dict[str, torch.Tensor], tokenizer: Tokenizer | None = None,
                    max_shard_bytes: int | None = None) -> None:
    """Write a checkpoint folder the way the official `save_pretrained` does: config.json,
    generation_config.json, and model.safetensors, or (over `max_shard_bytes`) shards
    model-0000K-of-0000N.safetensors with model.safetensors.index.json. The one writer for
    random, trained (train.py) and test checkpoints. `tokenizer`: also tokenizer.json in the
    folder (graspd's older layout only; official folders have none)."""
    out.mkdir(parents=True, exist_ok=True)
    for old in [*out.glob("model*.safetensors"), out / "model.safetensors.index.json", out / "tokenizer.json"]:
        old.unlink(missing_ok=True)  # a rewrite in another shape must not leave stale files behind
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    gen = {"_from_model_config": True, "bos_token_id": config.get("bos_token_id"),
           "eos_token_id": config.get("eos_token_id"), "pad_token_id": config.get("pad_token_id"),
           "transformers_version": config.get("transformers_version", "4.48.3")}
    (out / "generation_config.json").write_text(json.dumps(gen, indent=2) + "\n")
    if tokenizer is not None:
        tokenizer.save(str(out / "tokenizer.json"))
    weights = {k: v.contiguous() for k, v in weights.items()}
    size = {k: v.numel() * v.element_size() for k, v in weights.items()}
    total = sum(size.values())
    if max_shard_bytes is None or total <= max_shard_bytes:
        save_file(weights, str(out / "model.safetensors"), metadata={"format": "pt"})
        return
    shards: list[list[str]] = [[]]
    used = 0
    for k in weights:  # in insertion order, as save_pretrained fills shards
        if shards[-1] and used + size[k] > max_shard_bytes:
            shards.append([])
            used = 0
        shards[-1].append(k)
        used += size[k]
    weight_map = {}
    for i, keys in enumerate(shards, 1):
        name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
        save_file({k: weights[k] for k in keys}, str(out / name), metadata={"format": "pt"})
        weight_map.update({k: name for k in keys})
    index = {"metadata": {"total_size": total}, "weight_map": weight_map}
    (out / "model.safetensors.index.json").write_text(json.dumps(index, indent=2) + "\n")


LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")


def write_lora_adapter(out: Path, base: Path, config: dict, weights: dict[str, torch.Tensor], head: str,
                       seed: int, r: int = 4, alpha: float = 8.0) -> dict[str, torch.Tensor]:
    """A random PEFT LoRA adapter over `weights`, in PEFT's saved layout (get_peft_model_state_dict
    after the adapter name is dropped): `base_model.model.<module>.lora_A.weight` [r, in] and
    `.lora_B.weight` [out, r] for every decoder projection, and the action head as modules_to_save
    (`base_model.model.action_head.model.*`). B is random, not PEFT's zero init, so that merging
    changes the model. Returns the adapter's tensors."""
    g = torch.Generator().manual_seed(seed + 7919)
    sd: dict[str, torch.Tensor] = {}
    for k, w in weights.items():
        parts = k.split(".")
        if k.startswith("language_model.model.layers.") and parts[-2] in LORA_TARGETS and parts[-1] == "weight":
            mod = k[: -len(".weight")]
            n_out, n_in = w.shape
            sd[f"base_model.model.{mod}.lora_A.weight"] = torch.randn(r, n_in, generator=g) * n_in ** -0.5
            sd[f"base_model.model.{mod}.lora_B.weight"] = torch.randn(n_out, r, generator=g) * 0.05 * r ** -0.5
    modules_to_save = []
    if head == "mlp":
        modules_to_save = ["action_head"]
        for k, w in weights.items():
            if k.startswith("action_head."):
                sd[f"base_model.model.{k}"] = w + torch.randn(w.shape, generator=g) * 0.01
    sd = {k: v.to(weights["image_projector.linear.weight"].dtype).contiguous() for k, v in sd.items()}
    out.mkdir(parents=True, exist_ok=True)
    cfg = {
        "alpha_pattern": {}, "auto_mapping": None, "base_model_name_or_path": str(base), "bias": "none",
        "fan_in_fan_out": False, "inference_mode": True, "init_lora_weights": True, "layer_replication": None,
        "layers_pattern": None, "layers_to_transform": None, "loftq_config": {}, "lora_alpha": alpha,
        "lora_dropout": 0.05, "megatron_config": None, "megatron_core": "megatron.core",
        "modules_to_save": modules_to_save, "peft_type": "LORA", "r": r, "rank_pattern": {}, "revision": None,
        "target_modules": list(LORA_TARGETS), "task_type": None, "use_dora": False, "use_rslora": False,
    }
    (out / "adapter_config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    save_file(sd, str(out / "adapter_model.safetensors"), metadata={"format": "pt"})
    return sd


def default_tokenizer_out(out: Path) -> Path:
    return out.parent / f"{out.name}-tokenizer"


def write_checkpoint(out: Path, preset_name: str, head: str, seed: int, demo: bool, layout: str = "official",
                     tokenizer_out: Path | None = None, untied_head: bool = False, dtype: str = "fp32",
                     max_shard_bytes: int | None = None, lora_out: Path | None = None) -> Path | None:
    """A random checkpoint. official: the folder without tokenizer (PaliGemma2-shaped tokenizer to
    `tokenizer_out`, default OUT-tokenizer; returned), head tied unless `untied_head`. graspd: the
    older layout (tokenizer inside, head untied), returns None."""
    if layout not in ("official", "graspd"):
        raise ValueError(f"layout must be official or graspd, not {layout!r}")
    if head not in HEAD_NAMES:
        raise ValueError(f"head must be one of {sorted(HEAD_NAMES)}")
    p = PRESETS[preset_name]
    official = layout == "official"
    tied = official and not untied_head
    saved_tok = build_tokenizer(p, with_action=not official)
    run_tok = Tokenizer.from_str(saved_tok.to_str())
    if official:  # the ids the official processor produces: <action> (and <pos>) appended at run time
        run_tok.add_special_tokens([AddedToken(ACTION_TOKEN, special=True, normalized=False)])
        if head == "lm_new":
            run_tok.add_tokens(POS_TOKENS)
    elif head == "lm_new":
        raise ValueError("LM_new checkpoints are written in the official layout only")
    config = make_config(p, head, run_tok, seed, demo, preset_name, layout, tied, dtype)
    pos0 = run_tok.token_to_id("<pos0000>") if head == "lm_new" else None
    weights = random_weights(p, config, "lm" if head == "lm_new" else head, seed, demo, tied, pos0,
                             torch.bfloat16 if dtype == "bf16" else torch.float32)
    save_checkpoint(out, config, weights, None if official else saved_tok, max_shard_bytes)
    tok_dir = None
    if official:
        tok_dir = tokenizer_out or default_tokenizer_out(out)
        tok_dir.mkdir(parents=True, exist_ok=True)
        saved_tok.save(str(tok_dir / "tokenizer.json"))
    if lora_out is not None:
        write_lora_adapter(lora_out, out, config, weights, head, seed)
    n = sum(t.numel() for t in weights.values())
    log(f"wrote {out} ({layout} layout, {preset_name}, head={head}, seed={seed}, tied={tied}, {dtype}, "
        f"demo_friendly={demo}): {n:,} parameters" + (f"; tokenizer in {tok_dir}" if tok_dir else ""))
    return tok_dir


def _query_is_valid(ckpt: Path, image: Path, obj: str, tokenizer: Path | None) -> tuple[bool, str]:
    from .reference import ReferenceOptions, load_reference, run_query  # local import: heavy

    ref = load_reference(ckpt, ReferenceOptions(tokenizer=tokenizer))
    res = run_query(ref, image, obj)
    if not res.ok:
        return False, res.error or "failed"
    g = res.grasp
    inside = 0 <= g["x"] < WORKING_SIZE and 0 <= g["y"] < WORKING_SIZE and g["w"] > 0 and g["h"] > 0
    return inside, f"box {res.bbox_px} grasp {g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    ap.add_argument("--head", choices=sorted(HEAD_NAMES), default="mlp",
                    help="mlp (MLP), lm (LM_pretrained: <loc> grasp tokens), lm_new (LM_new: 1024 new <pos> tokens)")
    ap.add_argument("--layout", choices=["official", "graspd"], default="official",
                    help="official: as save_pretrained writes it, no tokenizer in the folder (default); "
                         "graspd: the older layout with tokenizer.json inside and an untied head")
    ap.add_argument("--tokenizer-out", type=Path, help="official layout: where the PaliGemma2-shaped "
                    "tokenizer goes (default: OUT-tokenizer beside OUT)")
    ap.add_argument("--untied-head", action="store_true",
                    help="official layout: write a separate random lm_head.weight (queries decode; see above)")
    ap.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32", help="weight dtype (released: bf16)")
    ap.add_argument("--shard-mb", type=float, help="split the weights into shards of at most this many MB "
                    "(+ model.safetensors.index.json), as save_pretrained does over its max_shard_size")
    ap.add_argument("--lora-out", type=Path, help="also write a random PEFT LoRA adapter over it to this folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--no-demo-friendly", action="store_true",
                    help="plain random weights (no <loc> bias in the LM head, default action-head range)")
    ap.add_argument("--require-valid", nargs=2, metavar=("IMAGE", "OBJECT"),
                    help="try seeds from --seed up until the reference decodes a valid box and an "
                         "in-image grasp on IMAGE for OBJECT")
    ap.add_argument("--max-tries", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    demo = not args.no_demo_friendly
    shard = int(args.shard_mb * 1e6) if args.shard_mb else None

    def write(seed: int) -> Path | None:
        return write_checkpoint(args.out, args.preset, args.head, seed, demo, args.layout, args.tokenizer_out,
                                args.untied_head, args.dtype, shard, args.lora_out)

    if not args.require_valid:
        write(args.seed)
        return
    image, obj = Path(args.require_valid[0]), args.require_valid[1]
    for seed in range(args.seed, args.seed + args.max_tries):
        tok = write(seed)
        ok, why = _query_is_valid(args.out, image, obj, tok)
        log(f"seed {seed}: {'valid' if ok else 'invalid'} ({why})")
        if ok:
            print(f"seed {seed}")
            return
    sys.exit(f"no seed in [{args.seed}, {args.seed + args.max_tries}) gives a valid query on {image}")


if __name__ == "__main__":
    main()
