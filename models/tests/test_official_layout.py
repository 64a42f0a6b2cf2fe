"""The official VCoT-Grasp checkpoint layout (issue 16): what `save_pretrained` writes, PaliGemma2's
tokenizer with `<action>`/`<pos>` added as the official processor adds them, every head the official
code defines, bf16 shards, LoRA adapters, and the official decoding arithmetic.

Run: .venv/bin/python -m pytest models/tests -q   (tiny models only)
"""

from __future__ import annotations

import json
import re
import shutil

import pytest
import torch
from safetensors.torch import load_file

from vcot.checkpoint import write_checkpoint
from vcot.common import load_checkpoint
from vcot.export import compare, export
from vcot.reference import HFRunner, decode_grasp_mlp, run_query
from vcot.runner import TorchScriptRunner
from vcot.scene import tabletop_scene

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("official")
    scene = d / "scene.png"
    tabletop_scene(seed=0).save(scene)
    return d, scene


def _official(work, head, seed=0, **kw):
    d, _ = work
    name = f"ck-{head}-{seed}-" + "-".join(f"{k}{v}" for k, v in sorted(kw.items()) if k != "lora_out")
    out = d / name
    tok = d / f"{name}-tokenizer"
    if not out.exists():
        write_checkpoint(out, "tiny", head, seed, demo=True, tokenizer_out=tok, **kw)
    return out, tok


def _parity(ref_model, pkg, scene, objs=("cup", "blue box")):
    ref, ts = HFRunner(ref_model, "prefix_bidirectional"), TorchScriptRunner(pkg)
    for obj in objs:
        rep = compare(run_query(ref, scene, obj), run_query(ts, scene, obj))
        assert all(v for k, v in rep.items() if k.endswith("_equal")), rep


@pytest.mark.parametrize("head,seed", [("mlp", 0), ("lm", 102), ("lm_new", 5)])
def test_official_layout_exports_with_paligemma_tokenizer(work, head, seed):
    d, scene = work
    ck, tok = _official(work, head, seed, max_shard_bytes=400_000)
    cfg = json.loads((ck / "config.json").read_text())
    assert cfg["model_type"] == "vcot_grasp" and cfg["arch_config"]["model_type"] == "vcot_grasp_architecture"
    assert cfg["arch_config"]["action_head"] == {"mlp": "MLP", "lm": "LM_pretrained", "lm_new": "LM_new"}[head]
    assert not (ck / "tokenizer.json").exists() and (ck / "model.safetensors.index.json").exists()
    weight_map = json.loads((ck / "model.safetensors.index.json").read_text())["weight_map"]
    assert len(set(weight_map.values())) > 1 and "language_model.lm_head.weight" not in weight_map  # tied
    # The saved tokenizer is PaliGemma2's: no <action>; the official processor appends it.
    saved = json.loads((tok / "tokenizer.json").read_text())
    assert "<action>" not in {t["content"] for t in saved["added_tokens"]}
    with pytest.raises(FileNotFoundError, match="--tokenizer"):
        load_checkpoint(ck)
    m = load_checkpoint(ck, tokenizer_dir=tok)
    assert m.tied_head and m.ids.action == cfg["dummy_action_token_index"] == m.ids.image + 1
    pkg = d / f"pkg-{head}-{seed}"
    manifest = export(ck, pkg, tokenizer=tok)
    ids = manifest["token_ids"]
    assert ids["action"] == cfg["dummy_action_token_index"]
    if head == "lm_new":  # 1024 <pos> tokens after <action>; rows = ids + 1024 padded to 8
        assert ids["grasp0"] == ids["action"] + 1
        assert cfg["text_config"]["vocab_size"] == -(-(ids["action"] + 1 + 1024) // 8) * 8
    else:
        assert "grasp0" not in ids
    _parity(m, pkg, scene)


@pytest.mark.parametrize("head,seed", [("mlp", 0), ("lm_new", 5)])
def test_paligemma_tokenizer_inside_the_checkpoint_is_treated_as_with_tokenizer(work, head, seed):
    """PaliGemma2's own tokenizer.json saved in the checkpoint folder (no <action>) gets <action>
    (and LM_new's <pos>) added as `--tokenizer` does, with the same id checks: the same package."""
    d, _ = work
    src, tok = _official(work, head, seed, max_shard_bytes=400_000)
    ck = d / f"ck-tok-inside-{head}"
    shutil.copytree(src, ck, dirs_exist_ok=True)
    shutil.copy(tok / "tokenizer.json", ck / "tokenizer.json")
    inside, beside = load_checkpoint(ck), load_checkpoint(src, tokenizer_dir=tok)
    assert inside.ids == beside.ids
    assert inside.tokenizer.to_str() == beside.tokenizer.to_str()
    a = export(ck, d / f"pkg-tok-inside-{head}")
    b = export(src, d / f"pkg-tok-beside-{head}", tokenizer=tok)
    assert a["token_ids"] == b["token_ids"]
    assert (d / f"pkg-tok-inside-{head}" / "tokenizer.json").read_text() == \
        (d / f"pkg-tok-beside-{head}" / "tokenizer.json").read_text()
    # The id checks still hold: a tokenizer inside whose <action> would land elsewhere is refused.
    from tokenizers import Tokenizer

    t = Tokenizer.from_file(str(tok / "tokenizer.json"))
    t.add_tokens(["<extra>"])
    t.save(str(ck / "tokenizer.json"))
    with pytest.raises(ValueError, match="dummy_action_token_index"):
        load_checkpoint(ck)


def test_lm_new_grasp_digits_come_from_pos_tokens(work):
    """LM_new's turn 2 decodes <posNNNN> tokens: the package's tokenizer holds them as the
    official processor adds them (plain added tokens), and their digits are the grasp."""
    ck, tok = _official(work, "lm_new", 5, max_shard_bytes=400_000)
    m = load_checkpoint(ck, tokenizer_dir=tok)
    ids = [m.ids.grasp0 + n for n in (512, 256, 100, 50, 1023)]
    assert m.tokenizer.decode(ids, skip_special_tokens=False) == "<pos0512><pos0256><pos0100><pos0050><pos1023>"
    assert m.tokenizer.encode("<pos0007>", add_special_tokens=False).ids == [m.ids.grasp0 + 7]


def test_graspllm_model_type_and_refusals(work):
    d, _ = work
    src, tok = _official(work, "mlp", 0, max_shard_bytes=400_000)
    ck = d / "ck-graspllm"
    shutil.copytree(src, ck, dirs_exist_ok=True)
    cfg = json.loads((src / "config.json").read_text())
    for model_type, ok in (("graspllm", True), ("vcot_grasp", True), ("llava", False)):
        (ck / "config.json").write_text(json.dumps({**cfg, "model_type": model_type}))
        if ok:
            assert load_checkpoint(ck, tokenizer_dir=tok).head == "mlp"
        else:
            with pytest.raises(ValueError, match="model_type is 'llava'"):
                load_checkpoint(ck, tokenizer_dir=tok)
    (ck / "config.json").write_text(json.dumps({**cfg, "arch_config": {**cfg["arch_config"], "action_head": "Diffusion"}}))
    with pytest.raises(ValueError, match="Diffusion.*not deterministic"):
        load_checkpoint(ck, tokenizer_dir=tok)
    # A tokenizer whose <action> lands elsewhere (one extra token before it) is not this model's.
    (ck / "config.json").write_text(json.dumps(cfg))
    bad_tok = d / "tok-shifted"
    bad_tok.mkdir(exist_ok=True)
    from tokenizers import Tokenizer

    t = Tokenizer.from_file(str(tok / "tokenizer.json"))
    t.add_tokens(["<extra>"])
    t.save(str(bad_tok / "tokenizer.json"))
    with pytest.raises(ValueError, match="dummy_action_token_index"):
        load_checkpoint(ck, tokenizer_dir=bad_tok)
    # A tokenizer with more ids than the embedding has rows.
    big = Tokenizer.from_file(str(tok / "tokenizer.json"))
    big.add_special_tokens(["<action>"])
    big.add_tokens([f"<more{i}>" for i in range(200)])
    big.save(str(bad_tok / "tokenizer.json"))
    with pytest.raises(ValueError, match="embedding has .* rows"):
        load_checkpoint(ck, tokenizer_dir=bad_tok)


def test_bf16_sharded_checkpoint_as_released(work):
    d, scene = work
    ck, tok = _official(work, "mlp", 0, dtype="bf16", max_shard_bytes=200_000)
    shards = sorted(ck.glob("model-*.safetensors"))
    assert len(shards) > 2 and all(t.dtype == torch.bfloat16 for f in shards for t in load_file(str(f)).values())
    pkg = d / "pkg-bf16-sharded"
    manifest = export(ck, pkg, dtype_name="bf16", tokenizer=tok)
    assert manifest["dtype"] == "bf16"
    _parity(load_checkpoint(ck, torch.bfloat16, tokenizer_dir=tok), pkg, scene, objs=("cup",))


def test_lora_adapter_is_merged_as_peft_merges(work):
    d, scene = work
    lora = d / "lora"
    ck, tok = _official(work, "mlp", 0, lora_out=lora)
    cfg = json.loads((lora / "adapter_config.json").read_text())
    a = load_file(str(lora / "adapter_model.safetensors"))
    base = load_file(str(ck / "model.safetensors"))
    scale = cfg["lora_alpha"] / cfg["r"]
    merged = load_checkpoint(ck, tokenizer_dir=tok, adapter_dir=lora)
    plain = load_checkpoint(ck, tokenizer_dir=tok)
    mod = "language_model.model.layers.1.mlp.down_proj"
    want = base[mod + ".weight"] + scale * a[f"base_model.model.{mod}.lora_B.weight"] @ a[f"base_model.model.{mod}.lora_A.weight"]
    got = merged.lm.model.layers[1].mlp.down_proj.weight
    assert torch.allclose(got, want, atol=1e-6) and not torch.allclose(got, base[mod + ".weight"], atol=1e-4)
    # modules_to_save: the adapter's action head replaces the base's.
    assert torch.equal(merged.action_head.model.fc1.weight, a["base_model.model.action_head.model.fc1.weight"])
    # Untouched weights stay the base's; the merged model answers differently.
    assert torch.equal(merged.projector.weight, plain.projector.weight)
    r_m = run_query(HFRunner(merged, "prefix_bidirectional"), scene, "cup")
    r_p = run_query(HFRunner(plain, "prefix_bidirectional"), scene, "cup")
    assert (r_m.tensors["turn1_step_logits"][0] - r_p.tensors["turn1_step_logits"][0]).abs().max() > 1e-3
    pkg = d / "pkg-lora"
    manifest = export(ck, pkg, tokenizer=tok, adapter=lora)
    assert manifest["source_checkpoint_sha256"] != export(ck, d / "pkg-nolora", tokenizer=tok)["source_checkpoint_sha256"]
    _parity(merged, pkg, scene, objs=("cup",))
    # Refusals name the reason.
    bad = d / "lora-dora"
    shutil.copytree(lora, bad, dirs_exist_ok=True)
    (bad / "adapter_config.json").write_text(json.dumps({**cfg, "use_dora": True}))
    with pytest.raises(ValueError, match="DoRA"):
        load_checkpoint(ck, tokenizer_dir=tok, adapter_dir=bad)


def test_mlp_pixels_follow_the_dtype_as_the_official_code():
    """int(a * 416) with the product in the tensor's dtype: in bf16, 160 of the 563 bf16 values in
    [0.05, 1) land a pixel away from the f64 product (issue 16), and decode_grasp_mlp gives the
    bf16 answer for bf16 actions, the f32 one for f32."""
    v = torch.arange(0, 1 << 16, dtype=torch.int32).to(torch.int16).view(torch.bfloat16)
    v = v[torch.isfinite(v) & (v >= 0.05) & (v < 1)].unique()
    assert len(v) == 563
    bf16 = [int(x * 416) for x in v]
    f64 = [int(float(x) * 416) for x in v]
    assert sum(a != b for a, b in zip(bf16, f64)) == 160
    tail = torch.zeros(18)
    tail[17] = 1.0
    for x in v[:50]:
        acts = torch.cat([x.float().repeat(4), tail])
        g16 = decode_grasp_mlp(acts.to(torch.bfloat16))
        assert g16["x"] == int(x * 416) and g16["theta_deg"] == 170.0
        assert decode_grasp_mlp(acts)["x"] == int(x.float() * 416)


def test_lora_over_a_paligemma_base_as_the_official_inference(work):
    """inference.py --use-lora builds the model from PaliGemma2's weights and loads the adapter
    (with the action head as modules_to_save) over it: a PaliGemma-named base without action head
    or arch_config, plus the adapter, loads as the same merged model."""
    from safetensors.torch import save_file

    d, _ = work
    lora = d / "lora"
    ck, tok = _official(work, "mlp", 0, lora_out=lora)
    w = load_file(str(ck / "model.safetensors"))
    rename = {"image_encoder.vision_model.": "model.vision_tower.vision_model.",
              "image_projector.linear.": "model.multi_modal_projector.linear.",
              "language_model.model.": "model.language_model."}
    base = d / "paligemma-base"
    base.mkdir(exist_ok=True)
    out = {}
    for k, t in w.items():
        for old, new in rename.items():
            if k.startswith(old):
                out[new + k[len(old):]] = t
    assert not any(k.startswith("action_head.") for k in out)
    save_file(out, str(base / "model.safetensors"))
    cfg = json.loads((ck / "config.json").read_text())
    cfg = {k: v for k, v in cfg.items() if k != "arch_config"} | {"model_type": "paligemma"}
    (base / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="cannot tell the head type"):
        load_checkpoint(base, tokenizer_dir=tok)
    got = load_checkpoint(base, tokenizer_dir=tok, adapter_dir=lora)
    want = load_checkpoint(ck, tokenizer_dir=tok, adapter_dir=lora)
    assert got.head == "mlp" and got.tied_head
    for a, b in ((got.lm.model.layers[0].self_attn.q_proj.weight, want.lm.model.layers[0].self_attn.q_proj.weight),
                 (got.projector.weight, want.projector.weight), (got.action_head.model.fc2.weight, want.action_head.model.fc2.weight)):
        assert torch.equal(a, b)


def test_adapter_saved_by_peft_merges_as_peft_merges(work):
    """Opt-in (needs `peft`, which the venv does not carry: PYTHONPATH=DIR with
    `pip install --target DIR --no-deps peft accelerate psutil`): an adapter that PEFT itself
    saves over the VCoT module tree (vision q/k/v too, the action head as modules_to_save) loads
    through --adapter exactly as PEFT's merge_and_unload merges it."""
    peft = pytest.importorskip("peft")
    import torch.nn as nn

    d, _ = work
    ck, tok = _official(work, "mlp", 0)
    m = load_checkpoint(ck, tokenizer_dir=tok)

    class Wrap(nn.Module):  # the official module names: image_encoder.vision_model, image_projector.linear
        def __init__(self, **mods):
            super().__init__()
            for k, v in mods.items():
                setattr(self, k, v)

    tree = Wrap(image_encoder=Wrap(vision_model=m.vision), image_projector=Wrap(linear=m.projector),
                language_model=m.lm, action_head=m.action_head)
    pm = peft.get_peft_model(tree, peft.LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, modules_to_save=["action_head"],
                                                   target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "down_proj"]))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for n, p in pm.named_parameters():
            if "lora_B" in n or "modules_to_save" in n:
                p.add_(torch.randn(p.shape, generator=g) * 0.05)
    out = d / "peft-adapter"
    pm.save_pretrained(str(out))
    want = {k: v.detach().clone() for k, v in pm.merge_and_unload().state_dict().items()}
    got = load_checkpoint(ck, tokenizer_dir=tok, adapter_dir=out)
    mods = {"image_encoder.vision_model.": got.vision, "image_projector.linear.": got.projector,
            "language_model.": got.lm, "action_head.": got.action_head}
    mine = {p + k: v for p, mod in mods.items() for k, v in mod.state_dict().items()}
    assert set(want) <= set(mine)
    assert max((mine[k] - want[k]).abs().max().item() for k in want) < 1e-6


def test_the_exports_last_line_gives_its_peak_memory(work, capsys):
    """Issue 38: the export's last line says how much memory it needed (each step runs in its own
    process: the export, the reference query, the package query), so an operator can size a
    machine for the 3B from the line a smaller export printed."""
    from vcot.export import main as export_main

    d, scene = work
    ck, tok = _official(work, "mlp", 0, max_shard_bytes=400_000)
    export_main(["--checkpoint", str(ck), "--tokenizer", str(tok), "--out", str(d / "pkg-peak"), "--quantize", "int8",
                 "--verify-image", str(scene)])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    m = re.fullmatch(r"\[done\] \S+: verified against the reference; peak resident (\d+\.\d\d) GiB "
                     r"\(export (\S+), reference (\S+), package (\S+)\)", last)
    assert m, last
    peak, steps = float(m.group(1)), [float(g) for g in m.groups()[1:]]
    assert peak == max(steps) and all(0.1 < s < 8 for s in steps), last
