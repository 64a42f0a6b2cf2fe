"""Shared pieces of the VCoT-Grasp Python tooling: constants, checkpoint loading, the action head,
the attention bias (`attn_bias`), libtorch's quantized engine.

Everything here follows the project's VCoT reference note (docs/spec/vcot-inference.md, "the spec"). The checkpoint loader
reads the *released* VCoT checkpoint layout (config.json + model.safetensors or a sharded
model-*.safetensors with an index, key prefixes `image_encoder.vision_model.`, `image_projector.linear.`,
`language_model.model.`, `language_model.lm_head.` (optional: tied when absent), `action_head.model.`),
so the same code path serves the random checkpoints written by checkpoint.py and the real
3B checkpoint. Two config layouts are read: the official one that `save_pretrained` writes
(`model_type` `vcot_grasp`, or `graspllm` in older code, nested `arch_config`, no tokenizer in
the folder: PaliGemma2's tokenizer comes from a separate folder and `<action>` (and `<posNNNN>`
for `LM_new`) is added as the official processor adds it), and graspd's own older one
(`model_type` `paligemma`, `tokenizer.json` in the folder). A PEFT LoRA adapter can be merged on
load (`adapter_dir`).

The model itself is built from transformers' own modules (SiglipVisionModel, Gemma2ForCausalLM),
so the reference pipeline checks our TorchScript export against code we did not write.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
from safetensors import safe_open
from tokenizers import AddedToken, Tokenizer
from transformers import Gemma2Config, Gemma2ForCausalLM, SiglipVisionConfig, SiglipVisionModel
from transformers.models.gemma2.modeling_gemma2 import Gemma2RotaryEmbedding, rotate_half

# --- graspd's own operators --------------------------------------------------------------------
# Exported packages may call these; the graspd runtime registers fast CPU kernels for them
# (src/model/kernels.cpp) under the same schema. Here they are ATen's own ops, so Python drives a
# package with HF's arithmetic bit for bit, and tracing records the graspd op by name.
def _rms_norm_aten(x: torch.Tensor, weight: torch.Tensor, eps: float) -> torch.Tensor:
    """transformers' Gemma2RMSNorm.forward, op for op (the runtime's fallback is the same in C++)."""
    xf = x.float()
    out = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)
    return (out * (1.0 + weight.float())).type_as(x)


def _rope_aten(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """transformers' apply_rotary_pos_emb for one tensor, op for op (queries and keys may keep
    different rows); x [B, H, T, D], cos and sin [B, T, D]."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    return (x * cos) + (rotate_half(x) * sin)


if not hasattr(torch.ops.graspd, "gelu_tanh"):  # once per process (the module may be re-imported)
    _GRASPD_LIB = torch.library.Library("graspd", "DEF")
    _GRASPD_LIB.define("gelu_tanh(Tensor self) -> Tensor")
    _GRASPD_LIB.impl("gelu_tanh", lambda x: nn.functional.gelu(x, approximate="tanh"), "CompositeExplicitAutograd")
    _GRASPD_LIB.define("rms_norm(Tensor self, Tensor weight, float eps) -> Tensor")
    _GRASPD_LIB.impl("rms_norm", _rms_norm_aten, "CompositeExplicitAutograd")
    _GRASPD_LIB.define("rope(Tensor self, Tensor cos, Tensor sin) -> Tensor")
    _GRASPD_LIB.impl("rope", _rope_aten, "CompositeExplicitAutograd")
ROPE_OP = "graspd::rope"  # the decoder's rotary step (export.py's _Layers calls it directly)


class GraspdGeluTanh(nn.Module):
    """HF's gelu_pytorch_tanh activation (GELUTanh) as graspd::gelu_tanh."""

    OP = "graspd::gelu_tanh"  # as the manifest's custom_ops name it

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.graspd.gelu_tanh(x)


class GraspdRMSNorm(nn.Module):
    """HF's Gemma2RMSNorm (same weight tensor, same eps) as graspd::rms_norm."""

    OP = "graspd::rms_norm"

    def __init__(self, norm: nn.Module) -> None:
        super().__init__()
        self.weight = norm.weight
        self.eps = float(norm.eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ops.graspd.rms_norm(x, self.weight, self.eps)


# --- Constants of the VCoT inference flow (spec §1-§4). ---------------------------------------
WORKING_SIZE = 416  # the working image W is 416x416; boxes and grasps are in W pixels (spec §0.5)
IMAGE_SIZE = 224  # SigLIP input size (spec §5)
NUM_IMAGE_TOKENS = 256  # (224/14)^2 patches per image: PaliGemma-224's; a model's own is VCoTModel.image_tokens
NUM_ACTION_TOKENS = 22  # turn-2 `<action>` placeholders for the MLP head (spec §4.1)
ANGLE_BINS = 18  # a[4..21] are logits of 10-degree bins (spec §4.2)
LOC_COUNT = 1024  # `<loc0000>`..`<loc1023>`
POS_COUNT = 1024  # `<pos0000>`..`<pos1023>`: the LM_new head's own grasp tokens (spec §4.4)
ACTION_TOKEN = "<action>"
POS_TOKENS = [f"<pos{i:04d}>" for i in range(POS_COUNT)]
# config.json model_type: the official save_pretrained's (current and pre-cfa3b96 code) and graspd's.
OFFICIAL_MODEL_TYPES = ("vcot_grasp", "graspllm")
CHECKPOINT_MODEL_TYPES = (*OFFICIAL_MODEL_TYPES, "paligemma")
# arch_config.action_head (the official names) -> (graspd head, grasp token set)
OFFICIAL_HEADS = {"MLP": ("mlp", None), "LM_pretrained": ("lm", "loc"), "LM_new": ("lm", "pos")}
TURN1_NEW_TOKENS = 4  # y1 x1 y2 x2 (spec §2.3)
LM_HEAD_NEW_TOKENS = 5  # x y w h theta for the LM_pretrained head (spec §4.4)
IMAGE_MEAN = (0.5, 0.5, 0.5)
IMAGE_STD = (0.5, 0.5, 0.5)
FINAL_SOFTCAP_DEFAULT = 30.0

# Key prefixes of the released checkpoint (spec §6.1) and the module each maps onto.
PREFIX_VISION = "image_encoder.vision_model."
PREFIX_PROJECTOR = "image_projector.linear."
PREFIX_LM = "language_model."
PREFIX_HEAD = "action_head."


def log(msg: str) -> None:
    """Progress goes to stderr so `--json` stdout stays machine-readable."""
    print(msg, file=sys.stderr, flush=True)


class MLPResNetBlock(nn.Module):
    """x + GELU(Linear(LayerNorm(x))): `ffn` = Sequential(LayerNorm, Linear, GELU).

    The index layout (ffn.0 = LayerNorm, ffn.1 = Linear, ffn.2 = GELU without parameters) is what
    gives the released checkpoint's key names `mlp_resnet_blocks.0.ffn.{0,1}.*` (spec §4.2).
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """The per-position MLP of VCoT's L1RegressionActionHead (spec §4.2), names as in the checkpoint."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_blocks: int = 1, output_dim: int = 1) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.act = nn.GELU()  # exact erf GELU; no parameters, so it does not appear in the checkpoint
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.act(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class ActionHead(nn.Module):
    """Wrapper so that parameter names read `action_head.model.*` like the released checkpoint."""

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_blocks: int = 1) -> None:
        super().__init__()
        self.model = MLPResNet(input_dim, hidden_dim, num_blocks)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        """hidden [A, D] (final-norm states at the `<action>` positions) -> [A] scalars."""
        return self.model(hidden).squeeze(-1)


@dataclass
class TokenIds:
    """Special ids, looked up in tokenizer.json by their text (never assumed)."""

    pad: int
    eos: int
    bos: int
    newline: int
    image: int
    action: int
    loc0: int
    loc_count: int = LOC_COUNT
    grasp0: int | None = None  # first grasp token of an LM head: <loc0000>, or <pos0000> for LM_new

    @staticmethod
    def from_tokenizer(tok: Tokenizer, grasp_tokens: str | None = None) -> "TokenIds":
        def need(text: str) -> int:
            tid = tok.token_to_id(text)
            if tid is None:
                raise ValueError(f"tokenizer.json has no token {text!r}; a VCoT tokenizer must define it")
            return tid

        ids = TokenIds(need("<pad>"), need("<eos>"), need("<bos>"), need("\n"), need("<image>"),
                       need("<action>"), need("<loc0000>"))
        last = need("<loc1023>")
        if last != ids.loc0 + LOC_COUNT - 1:
            raise ValueError(f"<loc> ids are not contiguous: <loc0000>={ids.loc0}, <loc1023>={last}")
        if grasp_tokens == "loc":
            ids.grasp0 = ids.loc0
        elif grasp_tokens == "pos":
            ids.grasp0 = need("<pos0000>")
            if need("<pos1023>") != ids.grasp0 + POS_COUNT - 1:
                raise ValueError("<pos> ids are not contiguous")
        return ids

    def as_manifest(self) -> dict[str, int]:
        out = {"pad": self.pad, "eos": self.eos, "bos": self.bos, "newline": self.newline,
               "image": self.image, "action": self.action, "loc0": self.loc0, "loc_count": self.loc_count}
        if self.grasp0 is not None and self.grasp0 != self.loc0:
            out["grasp0"] = self.grasp0  # LM_new only: the runtime reads <loc> grasps otherwise
        return out


def official_head(config: dict) -> str | None:
    """arch_config.action_head as the official code names it, refusing what graspd cannot run."""
    name = (config.get("arch_config") or {}).get("action_head")
    if name is None or name in OFFICIAL_HEADS:
        return name
    if name == "Diffusion":
        raise ValueError("arch_config.action_head='Diffusion': this head samples its grasp by DDIM from random "
                         "noise (10 steps, a DiT-S head), so it is not deterministic and has no graspd export; "
                         "graspd runs the MLP, LM_pretrained and LM_new heads")
    raise ValueError(f"arch_config.action_head={name!r} is not a head the official code defines "
                     f"(MLP, LM_pretrained, LM_new, Diffusion)")


def resolve_head(config: dict, weight_keys: set[str], override: str | None) -> str:
    """mlp | lm. The CLI wins (`lm_new` counts as lm); then config's arch_config.action_head; then
    the presence of head weights (a base checkpoint plus adapter may have no arch_config)."""
    if override:
        return "lm" if override == "lm_new" else override
    name = official_head(config)
    if name is not None:
        return OFFICIAL_HEADS[name][0]
    if any(k.startswith(PREFIX_HEAD) for k in weight_keys):
        return "mlp"
    raise ValueError("cannot tell the head type: config.json has no arch_config.action_head and the "
                     "weights have no action_head.*; pass --head mlp|lm|lm_new")


def grasp_token_set(config: dict, head: str, override: str | None) -> str | None:
    """None (MLP) | loc (LM_pretrained) | pos (LM_new)."""
    if head != "lm":
        return None
    if override == "lm_new" or (override is None and official_head(config) == "LM_new"):
        return "pos"
    return "loc"


def _safetensors_files(ckpt: Path) -> list[Path]:
    single = ckpt / "model.safetensors"
    if single.exists():
        return [single]
    index = ckpt / "model.safetensors.index.json"
    if index.exists():
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [ckpt / s for s in shards]
    raise FileNotFoundError(f"{ckpt}: neither model.safetensors nor model.safetensors.index.json")


def checkpoint_head(ckpt: Path, config: dict) -> str:
    """mlp | lm: the head a checkpoint folder holds, as load_checkpoint resolves it without an
    override (arch_config.action_head, else the presence of action_head.* weights)."""
    keys: set[str] = set()
    for f in _safetensors_files(ckpt):
        with safe_open(str(f), framework="pt") as st:
            keys.update(vcot_key(k) for k in st.keys())
    return resolve_head(config, keys, None)


def checkpoint_sha256(ckpt: Path, extra: list[Path] = ()) -> str:
    """Hash of config.json + every weight file (+ `extra`: adapter files), in order: identifies the
    export's source."""
    h = hashlib.sha256()
    for f in [ckpt / "config.json", *_safetensors_files(ckpt), *extra]:
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 24), b""):
                h.update(chunk)
    return h.hexdigest()


def _plain_keys(sub: dict) -> dict:
    """A sub-config without model_type and private keys (`_attn_implementation: flash_attention_2`
    in VCoT's training config, `_name_or_path`, ...): attention is chosen here, not by the file."""
    return {k: v for k, v in sub.items() if k != "model_type" and not k.startswith("_")}


ATTENTION_MODES = ("sdpa", "eager")


def resolve_attention(attention: str | None, attn_softcap: float | None) -> str:
    """The HF attention backend: as asked, else SDPA (what the released model's inference ran,
    §6.4) unless an attention soft-cap needs eager (SDPA has none)."""
    if attention is None:
        return "eager" if attn_softcap is not None else "sdpa"
    if attention not in ATTENTION_MODES:
        raise ValueError(f"attention must be one of {ATTENTION_MODES}, not {attention!r}")
    if attention == "sdpa" and attn_softcap is not None:
        raise ValueError("an attention soft-cap needs eager attention (SDPA has none)")
    return attention


def text_config_from(config: dict, attn_softcap: float | None) -> Gemma2Config:
    """Built eager: transformers 5 refuses SDPA for Gemma2 at construction (because of the
    soft-cap), where 4.48, which the released code pins, auto-selected it. HF looks the attention
    function up from the config at call time, so load_checkpoint switches it after construction."""
    tc = _plain_keys(config["text_config"])
    cfg = Gemma2Config(**tc, attn_implementation="eager")
    # SDPA in transformers 4.48 skipped the attention soft-cap (spec §6.4); eager with softcap None is
    # the same math, so the soft-cap is a switch here, not an attention backend choice.
    cfg.attn_logit_softcapping = attn_softcap
    return cfg


def vision_config_from(config: dict, attention: str = "eager") -> SiglipVisionConfig:
    vc = _plain_keys(config["vision_config"])
    vc.setdefault("image_size", IMAGE_SIZE)
    cfg = SiglipVisionConfig(**vc, attn_implementation=attention)
    if cfg.vision_use_head:
        raise ValueError("vision_config.vision_use_head must be false for PaliGemma")
    return cfg


@dataclass
class VCoTModel:
    """The four parts of a VCoT checkpoint, as transformers modules with the checkpoint's weights."""

    config: dict
    head: str  # "mlp" | "lm"
    vision: SiglipVisionModel
    projector: nn.Linear
    lm: Gemma2ForCausalLM
    action_head: ActionHead | None
    tokenizer: Tokenizer
    ids: TokenIds
    dtype: torch.dtype
    attn_softcap: float | None
    final_softcap: float | None
    tied_head: bool
    adapter: "LoraAdapter | None" = None

    @property
    def hidden_size(self) -> int:
        return self.lm.config.hidden_size

    @property
    def image_tokens(self) -> int:
        """`<image>` slots per image: (image_size / patch_size)², 256 for PaliGemma-224's 14-px
        patches; a from-scratch preset with larger patches has fewer (train.py LEARN_PRESETS)."""
        vc = self.vision.config
        return (vc.image_size // vc.patch_size) ** 2

    def normalizer(self) -> torch.Tensor:
        """Gemma's sqrt(D), as a tensor of the model dtype (4.48 multiplied by a bf16 constant)."""
        return torch.tensor(self.hidden_size ** 0.5, dtype=self.dtype)


def _fix_meta_buffers(vision: SiglipVisionModel, lm: Gemma2ForCausalLM) -> None:
    """Non-persistent buffers are not in the checkpoint; rebuild them after meta-device construction."""
    emb = vision.embeddings
    emb.position_ids = torch.arange(emb.num_positions).expand((1, -1))
    lm.model.rotary_emb = Gemma2RotaryEmbedding(lm.config)
    lm.model.embed_tokens.embed_scale = torch.tensor(lm.config.hidden_size ** 0.5)


def _head_geometry(files: list[Path], key_set: set[str], adapter: "LoraAdapter | None" = None) -> tuple[int, int]:
    """(hidden width, residual blocks) of the action head, read from the weight shapes."""
    key = PREFIX_HEAD + "model.fc1.weight"
    if key not in key_set:
        raise ValueError(f"MLP head requested but the checkpoint has no {key}")
    hidden = adapter.full[key].shape[0] if adapter is not None and key in adapter.full else None
    for f in files if hidden is None else []:
        with safe_open(str(f), framework="pt") as st:
            if key in st.keys():
                hidden = st.get_slice(key).get_shape()[0]
    blocks = {k.split(".")[3] for k in key_set if k.startswith(PREFIX_HEAD + "model.mlp_resnet_blocks.")}
    return hidden, len(blocks)


# Key prefixes of PaliGemma's own checkpoints (the LoRA base the official inference.py builds on):
# transformers 4.4x names, then the 4.52+ names. Mapped onto the VCoT names above.
PALIGEMMA_PREFIXES = (
    ("vision_tower.vision_model.", PREFIX_VISION), ("multi_modal_projector.linear.", PREFIX_PROJECTOR),
    ("model.vision_tower.vision_model.", PREFIX_VISION), ("model.multi_modal_projector.linear.", PREFIX_PROJECTOR),
    ("model.language_model.", PREFIX_LM + "model."), ("lm_head.", PREFIX_LM + "lm_head."),
)


def vcot_key(key: str) -> str:
    for old, new in PALIGEMMA_PREFIXES:
        if key.startswith(old):
            return new + key[len(old):]
    return key


def official_tokenizer(tok_dir: Path, grasp_tokens: str | None) -> Tokenizer:
    """PaliGemma2's tokenizer plus what the official VCoTGraspProcessor adds at run time:
    `tokenizer.add_special_tokens({"additional_special_tokens": [AddedToken("<action>",
    normalized=False, special=True)]})`, then for LM_new `tokenizer.add_tokens(POS_TOKENS)` (plain
    strings: normalized, not special). transformers' fast tokenizer hands both straight to
    `tokenizers`, so the same two calls here give the same ids (a token already present keeps its id)."""
    path = tok_dir / "tokenizer.json" if tok_dir.is_dir() else tok_dir
    if not path.exists():
        raise FileNotFoundError(f"{path} missing: --tokenizer takes PaliGemma2's tokenizer folder "
                                "(google/paligemma2-3b-mix-224, the one the official processor loads)")
    tok = Tokenizer.from_file(str(path))
    tok.add_special_tokens([AddedToken(ACTION_TOKEN, normalized=False, special=True)])
    if grasp_tokens == "pos":
        tok.add_tokens(POS_TOKENS)
    return tok


def _check_ids(ckpt: Path, config: dict, tok: Tokenizer, ids: TokenIds, rows: int, source: str) -> None:
    """The tokenizer's ids must be the ones the checkpoint was trained with."""
    for key, got in (("image_token_index", ids.image), ("dummy_action_token_index", ids.action),
                     ("bos_token_id", ids.bos), ("pad_token_id", ids.pad)):
        if key in config and config[key] != got:
            raise ValueError(f"{ckpt}/config.json {key}={config[key]} but {source} gives {got}: "
                             "not the tokenizer this checkpoint was trained with")
    n = tok.get_vocab_size(with_added_tokens=True)
    if n > rows:
        raise ValueError(f"{source} has {n} ids but the checkpoint's embedding has {rows} rows "
                         "(ids past the table have no embedding; a LM_new checkpoint needs its <pos> rows)")


@dataclass
class LoraAdapter:
    """A PEFT LoRA adapter (adapter_config.json + adapter_model.safetensors|.bin) in VCoT key names."""

    scale: float
    pairs: dict[str, tuple[torch.Tensor, torch.Tensor, str]]  # base weight key -> (A, B, linear|embedding)
    full: dict[str, torch.Tensor]  # modules_to_save / trained biases: replace the base's tensors
    files: list[Path]


PEFT_PREFIX = "base_model.model."


def load_adapter(d: Path) -> LoraAdapter:
    """Read PEFT's saved layout: keys `base_model.model.<module>.lora_A.weight` / `.lora_B.weight`
    (`lora_embedding_A` / `_B` for embeddings), and `base_model.model.<key>` for modules_to_save."""
    cfg_path = d / "adapter_config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{cfg_path} missing: --adapter takes a PEFT adapter folder")
    cfg = json.loads(cfg_path.read_text())

    def refuse(why: str) -> None:
        raise ValueError(f"{cfg_path}: {why}")

    if cfg.get("peft_type") != "LORA":
        refuse(f"peft_type is {cfg.get('peft_type')!r}; only LORA adapters can be merged")
    if cfg.get("use_dora"):
        refuse("use_dora: DoRA adapters are not supported")
    if cfg.get("fan_in_fan_out"):
        refuse("fan_in_fan_out is for GPT-2 style Conv1D layers; VCoT has none")
    if cfg.get("rank_pattern") or cfg.get("alpha_pattern"):
        refuse("per-module rank_pattern/alpha_pattern are not supported")
    r, alpha = int(cfg["r"]), float(cfg["lora_alpha"])
    scale = alpha / (math.sqrt(r) if cfg.get("use_rslora") else r)
    st_path, bin_path = d / "adapter_model.safetensors", d / "adapter_model.bin"
    if st_path.exists():
        from safetensors.torch import load_file

        sd, files = load_file(str(st_path)), [cfg_path, st_path]
    elif bin_path.exists():
        sd, files = torch.load(bin_path, map_location="cpu", weights_only=True), [cfg_path, bin_path]
    else:
        raise FileNotFoundError(f"{d}: neither adapter_model.safetensors nor adapter_model.bin")
    parts: dict[str, dict[str, torch.Tensor]] = {}
    full: dict[str, torch.Tensor] = {}
    for k, t in sd.items():
        if not k.startswith(PEFT_PREFIX):
            raise ValueError(f"{d}: adapter key {k!r} does not start with {PEFT_PREFIX!r}")
        k = vcot_key(k[len(PEFT_PREFIX):])
        for tag, kind in ((".lora_A.weight", "A"), (".lora_B.weight", "B"),
                          (".lora_embedding_A", "eA"), (".lora_embedding_B", "eB")):
            if k.endswith(tag):
                parts.setdefault(k[:-len(tag)] + ".weight", {})[kind] = t
                break
        else:
            if "lora_" in k:
                raise ValueError(f"{d}: adapter key {k!r} is no LoRA A/B matrix this merge knows")
            full[k] = t
    pairs = {}
    for key, p in parts.items():
        kind = "embedding" if "eA" in p or "eB" in p else "linear"
        a, b = (p.get("eA"), p.get("eB")) if kind == "embedding" else (p.get("A"), p.get("B"))
        if a is None or b is None or a.shape[0] != r or b.shape[-1] != r:
            raise ValueError(f"{d}: {key}: LoRA pair incomplete or not of rank r={r}")
        pairs[key] = (a, b, kind)
    return LoraAdapter(scale=scale, pairs=pairs, full=full, files=files)


def _merge_lora(w: torch.Tensor, a: torch.Tensor, b: torch.Tensor, kind: str, scale: float, key: str) -> torch.Tensor:
    """W + scale * B @ A (embeddings: + scale * (B @ A)^T), as PEFT's merge, computed in float32.
    (The official LoRA inference runs unmerged in bf16; the merged sum rounds once instead.)"""
    delta = b.float() @ a.float()
    if kind == "embedding":
        delta = delta.T
    if tuple(delta.shape) != tuple(w.shape):
        raise ValueError(f"adapter for {key}: delta {tuple(delta.shape)} does not fit the weight {tuple(w.shape)}")
    return (w.float() + scale * delta).to(w.dtype)


def load_checkpoint(ckpt: Path, dtype: torch.dtype = torch.float32, head_override: str | None = None,
                    attn_softcap: float | None = None, progress: bool = False,
                    attention: str | None = None, tokenizer_dir: Path | None = None,
                    adapter_dir: Path | None = None, int8_keep_float: tuple[str, ...] | None = None) -> VCoTModel:
    """Load a VCoT checkpoint folder (official or graspd layout) into transformers modules.

    Modules are built on the meta device and the tensors assigned as loaded (shard by shard,
    tensor by tensor, cast to `dtype` as read), so a 3B checkpoint costs its own size in memory
    once, not a random init plus a copy. `tokenizer_dir`: PaliGemma2's tokenizer (required when the
    folder has none, as official checkpoints do not). `adapter_dir`: a PEFT LoRA adapter merged in.
    `int8_keep_float`: not None, the Linear layers become torch.ao dynamic int8 as their tensors
    arrive (StreamingInt8; all but those whose name contains one of the given parts), so the fp32
    model never exists whole: the released 3B's int8 export holds 13 GiB less at its peak.
    """
    ckpt = Path(ckpt)
    config = json.loads((ckpt / "config.json").read_text())
    if config.get("model_type") not in CHECKPOINT_MODEL_TYPES:
        raise ValueError(f"{ckpt}/config.json: model_type is {config.get('model_type')!r}, expected one of "
                         f"{CHECKPOINT_MODEL_TYPES} (official save_pretrained: vcot_grasp, older code: graspllm)")
    for sub in ("text_config", "vision_config"):
        if not isinstance(config.get(sub), dict):
            raise ValueError(f"{ckpt}/config.json: no {sub} object")
    attention = resolve_attention(attention, attn_softcap)
    tcfg = text_config_from(config, attn_softcap)
    vcfg = vision_config_from(config, attention)
    files = _safetensors_files(ckpt)
    adapter = load_adapter(Path(adapter_dir)) if adapter_dir is not None else None

    keys: list[tuple[Path, str, str]] = []  # (file, key in file, VCoT key)
    for f in files:
        with safe_open(str(f), framework="pt") as st:
            keys.extend((f, k, vcot_key(k)) for k in st.keys())
    key_set = {v for _, _, v in keys}
    if adapter is not None:
        missing_base = sorted(k for k in adapter.pairs if k not in key_set)
        if missing_base:
            raise ValueError(f"{adapter_dir}: LoRA targets with no base weight in {ckpt}, e.g. {missing_base[:3]}")
        key_set |= set(adapter.full)
    head = resolve_head(config, key_set, head_override)
    grasp_tokens = grasp_token_set(config, head, head_override)
    # The tokenizer before the weights: a missing or mismatched one fails in seconds, not after a 3B load.
    if tokenizer_dir is not None:
        tokenizer = official_tokenizer(Path(tokenizer_dir), grasp_tokens)
        source = f"the tokenizer from {tokenizer_dir} (+ <action>{' + <pos> tokens' if grasp_tokens == 'pos' else ''})"
    else:
        tok_path = ckpt / "tokenizer.json"
        if not tok_path.exists():
            raise FileNotFoundError(
                f"{ckpt} has no tokenizer.json (official checkpoints do not ship one): pass --tokenizer DIR "
                "with PaliGemma2's tokenizer (google/paligemma2-3b-mix-224), to which <action> is added "
                "as the official processor does")
        tokenizer = Tokenizer.from_file(str(tok_path))
        source = str(tok_path)
        if tokenizer.token_to_id(ACTION_TOKEN) is None:
            # PaliGemma2's own tokenizer saved beside the weights: treated as --tokenizer treats it
            # (<action>, and <pos> for LM_new, added as the official processor adds them), with the
            # same id checks below.
            tokenizer = official_tokenizer(tok_path, grasp_tokens)
            source = f"{tok_path} (PaliGemma2's, + <action>{' + <pos> tokens' if grasp_tokens == 'pos' else ''})"
    try:
        ids = TokenIds.from_tokenizer(tokenizer, grasp_tokens)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None
    _check_ids(ckpt, config, tokenizer, ids, tcfg.vocab_size, source)  # the weights' rows = vocab_size

    with torch.device("meta"):
        vision = SiglipVisionModel(vcfg)
        projector = nn.Linear(vcfg.hidden_size, tcfg.hidden_size, bias=True)
        lm = Gemma2ForCausalLM(tcfg)
        lm.config._attn_implementation = attention  # see text_config_from
        action_head = None
        if head == "mlp":
            action_head = ActionHead(tcfg.hidden_size, *_head_geometry(files, key_set, adapter))

    groups: dict[str, tuple[nn.Module, dict[str, torch.Tensor]]] = {
        PREFIX_VISION: (vision, {}), PREFIX_PROJECTOR: (projector, {}), PREFIX_LM: (lm, {}),
    }
    if action_head is not None:
        groups[PREFIX_HEAD] = (action_head, {})
    tied = PREFIX_LM + "lm_head.weight" not in key_set
    int8 = None if int8_keep_float is None else StreamingInt8(
        {p: mod for p, (mod, _) in groups.items()}, int8_keep_float)
    unexpected: list[str] = []
    full = dict(adapter.full) if adapter is not None else {}
    in_files = {v for _, _, v in keys}
    sources: list[tuple[Path | None, str, str]] = keys + [(None, k, k) for k in full if k not in in_files]
    n = len(sources)
    seen_layers: set[str] = set()
    for i, (f, k, vk) in enumerate(sources):
        if progress and vk.startswith(PREFIX_LM + "model.layers."):
            layer = vk.split(".")[3]
            if layer not in seen_layers:
                seen_layers.add(layer)
                log(f"  decoder layer {len(seen_layers)}/{tcfg.num_hidden_layers}")
        prefix = next((p for p in groups if vk.startswith(p)), None)
        if prefix is None:
            if vk.startswith(PREFIX_HEAD) and head == "lm":
                continue  # an MLP head's weights are ignored when the LM head is asked for
            unexpected.append(k)
            continue
        if vk in full:
            t = full[vk].to(dtype)
        else:
            with safe_open(str(f), framework="pt") as st:
                t = st.get_tensor(k).to(dtype)
        if adapter is not None and vk in adapter.pairs:
            a, b, kind = adapter.pairs[vk]
            t = _merge_lora(t, a, b, kind, adapter.scale, vk)
        local = vk[len(prefix):]
        if int8 is not None and int8.takes(prefix, local):
            int8.add(prefix, local, t)
        else:
            groups[prefix][1][local] = t
        if int8 is not None and tied and vk == PREFIX_LM + "model.embed_tokens.weight" \
                and int8.takes(PREFIX_LM, "lm_head.weight"):
            int8.add(PREFIX_LM, "lm_head.weight", t)  # the tied head's int8 copy, from the fp32 rows
        del t
        if progress and (i % 100 == 0 or i == n - 1):
            log(f"  loading tensors {i + 1}/{n}")
    if unexpected:
        raise ValueError(f"{ckpt}: {len(unexpected)} weight keys match no VCoT module, e.g. {unexpected[:5]}")
    if adapter is not None and progress:
        log(f"  merged LoRA adapter {adapter_dir}: {len(adapter.pairs)} matrices (scale {adapter.scale:g}), "
            f"{len(adapter.full)} tensors replaced")

    lm_sd = groups[PREFIX_LM][1]
    head_int8 = int8 is not None and int8.takes(PREFIX_LM, "lm_head.weight")
    if tied and not head_int8:
        # The released checkpoint ties the LM head to the embedding (spec §6.1).
        lm_sd["lm_head.weight"] = lm_sd["model.embed_tokens.weight"]
    for prefix, (module, sd) in groups.items():
        missing, extra = module.load_state_dict(sd, strict=False, assign=True)
        if int8 is not None:
            missing = int8.install(prefix, module, missing)
        if missing or extra:
            raise ValueError(f"{ckpt}: weights under {prefix!r} do not fit the config: "
                             f"missing {missing[:5]}, unexpected {extra[:5]}")
    if tied and not head_int8:
        lm.lm_head.weight = lm.model.embed_tokens.weight
    _fix_meta_buffers(vision, lm)
    for name, t in [*vision.named_buffers(), *lm.named_buffers()]:
        if t.is_meta:
            raise RuntimeError(f"buffer {name} was not restored after meta construction")
    for m in (vision, projector, lm, action_head):
        if m is not None:
            m.eval().requires_grad_(False)

    return VCoTModel(config=config, head=head, vision=vision, projector=projector, lm=lm,
                     action_head=action_head, tokenizer=tokenizer, ids=ids, dtype=dtype,
                     attn_softcap=attn_softcap, final_softcap=tcfg.final_logit_softcapping, tied_head=tied,
                     adapter=adapter)


class StreamingInt8:
    """torch.ao dynamic int8 for a checkpoint's Linear layers while it loads: each layer is
    quantized as soon as its weight (and bias) arrive, and its fp32 tensors are dropped then.
    The result is what `quantize_dynamic(inplace=True)` makes of the whole fp32 model (it swaps
    each Linear for `nnqd.Linear.from_float` of it with the default dynamic qconfig), bit for
    bit, without the fp32 model. Like it, it swaps children only: a group that is itself one
    Linear (the projector) stays fp32. `keep_float`: name parts of layers left fp32 (export.prepare_model)."""

    def __init__(self, groups: dict[str, nn.Module], keep_float: tuple[str, ...]) -> None:
        self.targets = {(p, n): sub for p, mod in groups.items() for n, sub in mod.named_modules()
                        if n and isinstance(sub, nn.Linear) and not any(k in n for k in keep_float)}
        self.pending: dict[tuple[str, str], dict[str, torch.Tensor]] = {}
        self.done: dict[tuple[str, str], nn.Module] = {}

    def takes(self, prefix: str, local: str) -> bool:
        owner, _, leaf = local.rpartition(".")
        return leaf in ("weight", "bias") and (prefix, owner) in self.targets

    def add(self, prefix: str, local: str, t: torch.Tensor) -> None:
        from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear
        from torch.ao.quantization import default_dynamic_qconfig

        owner, _, leaf = local.rpartition(".")
        key = (prefix, owner)
        parts = self.pending.setdefault(key, {})
        parts[leaf] = t
        lin = self.targets[key]
        if "weight" not in parts or (lin.bias is not None and "bias" not in parts):
            return
        del self.pending[key]
        fp32 = nn.Linear(lin.in_features, lin.out_features, bias=lin.bias is not None, device="meta")
        fp32.weight = nn.Parameter(parts["weight"], requires_grad=False)
        if lin.bias is not None:
            fp32.bias = nn.Parameter(parts["bias"], requires_grad=False)
        fp32.qconfig = default_dynamic_qconfig
        self.done[key] = DynamicLinear.from_float(fp32)

    def install(self, prefix: str, module: nn.Module, missing: list[str]) -> list[str]:
        """Swaps the group's int8 layers in; returns `missing` less the keys they supplied."""
        supplied = set()
        for (p, owner), q in self.done.items():
            if p != prefix:
                continue
            parent, _, name = owner.rpartition(".")
            setattr(module.get_submodule(parent), name, q)
            supplied |= {f"{owner}.weight", f"{owner}.bias"}
        return [k for k in missing if k not in supplied]


def dtype_from_name(name: str) -> torch.dtype:
    return {"fp32": torch.float32, "bf16": torch.bfloat16}[name]


def sqrt_hidden(d: int) -> float:
    return math.sqrt(d)


# --- The attention bias (spec §6.3-6.4): the reference's, TorchScriptRunner's, the runtime's ------
MASK_MODES = ("prefix_bidirectional", "causal")


def attn_bias(q_len: int, past: int, prefix_len: int, mode: str, dtype: torch.dtype) -> torch.Tensor:
    """Additive mask [1,1,q_len,past+q_len]: 0 visible, finfo.min blocked.

    Query i sits at absolute index past+i. prefix_bidirectional: every key < prefix_len is visible
    to every query, later keys causally (PaliGemma prefix-LM, what VCoT's SDPA eval ran). causal:
    key j visible iff j <= query index (what FA2 training ran). §6.3-6.4.
    """
    q = torch.arange(past, past + q_len)[:, None]
    k = torch.arange(past + q_len)[None, :]
    visible = k <= q
    if mode == "prefix_bidirectional":
        visible = visible | (k < prefix_len)
    elif mode != "causal":
        raise ValueError(f"mask mode {mode!r} not in {MASK_MODES}")
    bias = torch.zeros(q_len, past + q_len, dtype=dtype)
    bias.masked_fill_(~visible, torch.finfo(dtype).min)
    return bias[None, None]


# --- libtorch's quantized engine (int8 packages, the screened head's int8 copy) ------------------
INT8_DOT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")  # one instruction per 4 int8 products


def cpu_has_int8_dot(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether this CPU has int8 dot-product instructions (VNNI or AMX), from /proc/cpuinfo."""
    try:
        flags = cpuinfo.read_text().split()
    except OSError:
        return False
    return any(f in flags for f in INT8_DOT_FLAGS)


def resolve_quant_engine(engine: str | None, quantize: str | None) -> str:
    """The engine asked for, else: int8 packages onednn where libtorch has it and the CPU has
    VNNI/AMX (int8 Linear there: 3-4x fbgemm's speed on prefill shapes), else x86 (fbgemm).
    Without VNNI oneDNN's int8 is the slower one (an AVX-512 Xeon: turn 1 of the small model
    102 ms against fbgemm's 74 ms). fp32 packages' screened head packs its int8 copy for fbgemm
    (faster for one row: 1.8 against oneDNN's 3.1 ms)."""
    if engine:
        return engine
    onednn = "onednn" in torch.backends.quantized.supported_engines
    return "onednn" if quantize and onednn and cpu_has_int8_dot() else "x86"


def set_quant_engine(engine: str) -> None:
    """int8 weights are packed for the engine current when they are quantized or loaded."""
    if engine not in torch.backends.quantized.supported_engines:
        raise SystemExit(f"quantized engine {engine!r} not in {torch.backends.quantized.supported_engines}")
    torch.backends.quantized.engine = engine


def box_or_eos_token(logits: torch.Tensor, ids: TokenIds) -> int:
    """Turn 1's first token when greedy gave `<eos>`. A model trained with absent-object prompts
    (train.py --absent-ratio) answers `<eos>` for "not in view", while a box's first `<loc>` is
    spread over neighbouring bins (soft targets): greedy then prefers `<eos>` whenever it beats
    the single likeliest bin, though a box is the likelier answer. So the choice is made by total
    probability, all `<loc>` tokens against `<eos>`: if the `<loc>` mass wins, the likeliest
    `<loc>` (first on ties) replaces `<eos>`. A model never trained to answer `<eos>` first (the
    official checkpoints) is not affected: for it greedy never stops there."""
    p = torch.softmax(logits.double(), dim=-1)
    locs = p[ids.loc0:ids.loc0 + ids.loc_count]
    if float(locs.sum()) > float(p[ids.eos]):
        return ids.loc0 + int(torch.argmax(logits[ids.loc0:ids.loc0 + ids.loc_count]))
    return ids.eos
