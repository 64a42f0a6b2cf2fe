"""Shared pieces of the VCoT-Grasp Python tooling: constants, checkpoint loading, the action head.

Everything here follows the project's VCoT fact sheet (../shared/docs/vcot-inference.md beside the checkout) ("the spec"). The checkpoint loader
reads the *released* VCoT checkpoint layout (config.json + model.safetensors or a sharded
model-*.safetensors with an index, key prefixes `image_encoder.vision_model.`, `image_projector.linear.`,
`language_model.model.`, `language_model.lm_head.` (optional: tied when absent), `action_head.model.`),
so the same code path serves the random checkpoints written by make_checkpoint.py and the real
3B checkpoint.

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
from tokenizers import Tokenizer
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
NUM_IMAGE_TOKENS = 256  # (224/14)^2 patches per image
NUM_ACTION_TOKENS = 22  # turn-2 `<action>` placeholders for the MLP head (spec §4.1)
ANGLE_BINS = 18  # a[4..21] are logits of 10-degree bins (spec §4.2)
LOC_COUNT = 1024  # `<loc0000>`..`<loc1023>`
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

    @staticmethod
    def from_tokenizer(tok: Tokenizer) -> "TokenIds":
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
        return ids

    def as_manifest(self) -> dict[str, int]:
        return {"pad": self.pad, "eos": self.eos, "bos": self.bos, "newline": self.newline,
                "image": self.image, "action": self.action, "loc0": self.loc0, "loc_count": self.loc_count}


def resolve_head(config: dict, weight_keys: set[str], override: str | None) -> str:
    """mlp | lm. The CLI wins; then config's arch_config.action_head; then the presence of head weights.

    The released checkpoint's own config may omit the head type (spec §11), hence the fallbacks.
    """
    if override:
        return override
    name = (config.get("arch_config") or {}).get("action_head")
    if name == "MLP":
        return "mlp"
    if name in ("LM_pretrained",):
        return "lm"
    if name is not None:
        raise ValueError(f"arch_config.action_head={name!r} is not supported (only MLP and LM_pretrained)")
    if any(k.startswith(PREFIX_HEAD) for k in weight_keys):
        return "mlp"
    raise ValueError("cannot tell the head type: config.json has no arch_config.action_head and the "
                     "weights have no action_head.*; pass --head mlp|lm")


def _safetensors_files(ckpt: Path) -> list[Path]:
    single = ckpt / "model.safetensors"
    if single.exists():
        return [single]
    index = ckpt / "model.safetensors.index.json"
    if index.exists():
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        return [ckpt / s for s in shards]
    raise FileNotFoundError(f"{ckpt}: neither model.safetensors nor model.safetensors.index.json")


def checkpoint_sha256(ckpt: Path) -> str:
    """Hash of config.json + every weight file, in order: identifies the export's source."""
    h = hashlib.sha256()
    for f in [ckpt / "config.json", *_safetensors_files(ckpt)]:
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

    @property
    def hidden_size(self) -> int:
        return self.lm.config.hidden_size

    def normalizer(self) -> torch.Tensor:
        """Gemma's sqrt(D), as a tensor of the model dtype (4.48 multiplied by a bf16 constant)."""
        return torch.tensor(self.hidden_size ** 0.5, dtype=self.dtype)


def _fix_meta_buffers(vision: SiglipVisionModel, lm: Gemma2ForCausalLM) -> None:
    """Non-persistent buffers are not in the checkpoint; rebuild them after meta-device construction."""
    emb = vision.embeddings
    emb.position_ids = torch.arange(emb.num_positions).expand((1, -1))
    lm.model.rotary_emb = Gemma2RotaryEmbedding(lm.config)
    lm.model.embed_tokens.embed_scale = torch.tensor(lm.config.hidden_size ** 0.5)


def _head_geometry(files: list[Path], key_set: set[str]) -> tuple[int, int]:
    """(hidden width, residual blocks) of the action head, read from the weight shapes."""
    key = PREFIX_HEAD + "model.fc1.weight"
    if key not in key_set:
        raise ValueError(f"MLP head requested but the checkpoint has no {key}")
    for f in files:
        with safe_open(str(f), framework="pt") as st:
            if key in st.keys():
                hidden = st.get_slice(key).get_shape()[0]
    blocks = {k.split(".")[3] for k in key_set if k.startswith(PREFIX_HEAD + "model.mlp_resnet_blocks.")}
    return hidden, len(blocks)


def load_checkpoint(ckpt: Path, dtype: torch.dtype = torch.float32, head_override: str | None = None,
                    attn_softcap: float | None = None, progress: bool = False,
                    attention: str | None = None) -> VCoTModel:
    """Load a VCoT checkpoint folder (released layout) into transformers modules.

    Modules are built on the meta device and the tensors assigned as loaded, so a 3B checkpoint
    costs its own size in memory once, not a random init plus a copy.
    """
    ckpt = Path(ckpt)
    config = json.loads((ckpt / "config.json").read_text())
    if config.get("model_type") != "paligemma":
        raise ValueError(f"{ckpt}/config.json: model_type is {config.get('model_type')!r}, expected 'paligemma'")
    attention = resolve_attention(attention, attn_softcap)
    tcfg = text_config_from(config, attn_softcap)
    vcfg = vision_config_from(config, attention)
    files = _safetensors_files(ckpt)

    keys: list[tuple[Path, str]] = []
    for f in files:
        with safe_open(str(f), framework="pt") as st:
            keys.extend((f, k) for k in st.keys())
    key_set = {k for _, k in keys}
    head = resolve_head(config, key_set, head_override)

    with torch.device("meta"):
        vision = SiglipVisionModel(vcfg)
        projector = nn.Linear(vcfg.hidden_size, tcfg.hidden_size, bias=True)
        lm = Gemma2ForCausalLM(tcfg)
        lm.config._attn_implementation = attention  # see text_config_from
        action_head = None
        if head == "mlp":
            action_head = ActionHead(tcfg.hidden_size, *_head_geometry(files, key_set))

    groups: dict[str, tuple[nn.Module, dict[str, torch.Tensor]]] = {
        PREFIX_VISION: (vision, {}), PREFIX_PROJECTOR: (projector, {}), PREFIX_LM: (lm, {}),
    }
    if action_head is not None:
        groups[PREFIX_HEAD] = (action_head, {})
    unexpected: list[str] = []
    n = len(keys)
    seen_layers: set[str] = set()
    for i, (f, k) in enumerate(keys):
        if progress and k.startswith(PREFIX_LM + "model.layers."):
            layer = k.split(".")[3]
            if layer not in seen_layers:
                seen_layers.add(layer)
                log(f"  decoder layer {len(seen_layers)}/{tcfg.num_hidden_layers}")
        prefix = next((p for p in groups if k.startswith(p)), None)
        if prefix is None:
            if k.startswith(PREFIX_HEAD) and head == "lm":
                continue  # an MLP head's weights are ignored when the LM head is asked for
            unexpected.append(k)
            continue
        with safe_open(str(f), framework="pt") as st:
            groups[prefix][1][k[len(prefix):]] = st.get_tensor(k).to(dtype)
        if progress and (i % 100 == 0 or i == n - 1):
            log(f"  loading tensors {i + 1}/{n}")
    if unexpected:
        raise ValueError(f"{ckpt}: {len(unexpected)} weight keys match no VCoT module, e.g. {unexpected[:5]}")

    lm_sd = groups[PREFIX_LM][1]
    tied = "lm_head.weight" not in lm_sd
    if tied:
        # The released checkpoint ties the LM head to the embedding (spec §6.1).
        lm_sd["lm_head.weight"] = lm_sd["model.embed_tokens.weight"]
    for prefix, (module, sd) in groups.items():
        missing, extra = module.load_state_dict(sd, strict=False, assign=True)
        if missing or extra:
            raise ValueError(f"{ckpt}: weights under {prefix!r} do not fit the config: "
                             f"missing {missing[:5]}, unexpected {extra[:5]}")
    if tied:
        lm.lm_head.weight = lm.model.embed_tokens.weight
    _fix_meta_buffers(vision, lm)
    for name, t in [*vision.named_buffers(), *lm.named_buffers()]:
        if t.is_meta:
            raise RuntimeError(f"buffer {name} was not restored after meta construction")
    for m in (vision, projector, lm, action_head):
        if m is not None:
            m.eval().requires_grad_(False)

    tok_path = ckpt / "tokenizer.json"
    if not tok_path.exists():
        raise FileNotFoundError(f"{tok_path} missing: the (gated) PaliGemma tokenizer must ship with the weights")
    tokenizer = Tokenizer.from_file(str(tok_path))
    ids = TokenIds.from_tokenizer(tokenizer)
    for key, got in (("image_token_index", ids.image), ("dummy_action_token_index", ids.action),
                     ("bos_token_id", ids.bos), ("pad_token_id", ids.pad)):
        if key in config and config[key] != got:
            raise ValueError(f"config.json {key}={config[key]} but tokenizer.json says {got}")
    return VCoTModel(config=config, head=head, vision=vision, projector=projector, lm=lm,
                     action_head=action_head, tokenizer=tokenizer, ids=ids, dtype=dtype,
                     attn_softcap=attn_softcap, final_softcap=tcfg.final_logit_softcapping, tied_head=tied)


def dtype_from_name(name: str) -> torch.dtype:
    return {"fp32": torch.float32, "bf16": torch.bfloat16}[name]


def sqrt_hidden(d: int) -> float:
    return math.sqrt(d)
