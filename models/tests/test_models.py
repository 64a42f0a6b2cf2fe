"""Tests of the Python side: spec rules, tokenizer layout, checkpoint loading paths, export parity.

Run: .venv/bin/python -m pytest models/tests -q   (~1 min on 2 cores; tiny models only)
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file, save_file

from vcot import common
from vcot.checkpoint import PRESETS, build_tokenizer, write_checkpoint
from vcot.common import attn_bias, load_checkpoint
from vcot.convert_dataset import convert
from vcot.dataset import generate
from vcot.export import compare, export, prepare_model
from vcot.reference import (
    HFRunner, box_from_locs, crop_region, decode_grasp_mlp, decode_locs, run_query, siglip_pixels, working_image,
)
from vcot.runner import TorchScriptRunner
from vcot.scene import tabletop_scene

torch.set_num_threads(1)


# --- spec rules ---------------------------------------------------------------------------------
@pytest.mark.parametrize("box,region", [
    ((100, 120, 180, 200), (85, 105, 195, 215)),
    ((5, 400, 25, 414), (0, 316, 100, 416)),
    ((200, 10, 390, 60), (185, 0, 405, 220)),
    ((0, 0, 416, 416), (0, 0, 416, 416)),
    ((0, 0, 1, 1), (0, 0, 416, 416)),
])
def test_crop_rule_matches_spec_table(box, region):
    assert crop_region(box) == region


def test_box_decode_worked_example():
    locs = decode_locs("<loc0300><loc0200><loc0700><loc0650>", 4)
    assert locs == [300, 200, 700, 650]
    assert box_from_locs(locs) == ((81, 121, 264, 284), None)


@pytest.mark.parametrize("text,locs", [("<loc0300><loc0200><loc0700>", None), ("<loc0300><loc0200>a1<loc0700><loc0650>", None)])
def test_box_decode_needs_exactly_four_numbers(text, locs):
    assert decode_locs(text, 4) is locs


def test_degenerate_box_is_an_error():
    box, err = box_from_locs([300, 200, 300, 650])
    assert box is None and "y2>y1" in err


def test_mlp_grasp_decode_truncates_and_bins():
    a = torch.zeros(22)
    a[:4] = torch.tensor([0.5, 0.25, 0.1, 0.9999])
    a[4 + 7] = 3.0
    assert decode_grasp_mlp(a) == {"x": 208, "y": 104, "w": 41, "h": 415, "theta_deg": 70.0}


def test_attn_bias_modes():
    pb = attn_bias(3, 0, 3, "prefix_bidirectional", torch.float32)
    assert (pb == 0).all()
    c = attn_bias(3, 0, 3, "causal", torch.float32)
    assert c[0, 0, 0, 1] < -1e30 and c[0, 0, 2, 0] == 0
    step = attn_bias(1, 5, 3, "causal", torch.float32)
    assert step.shape == (1, 1, 1, 6) and (step == 0).all()


def test_pixels_match_transformers_siglip_processor():
    from transformers.models.siglip.image_processing_pil_siglip import SiglipImageProcessorPil

    proc = SiglipImageProcessorPil(do_resize=True, size={"height": 224, "width": 224}, resample=3, do_rescale=True,
                                   rescale_factor=1 / 255, do_normalize=True, image_mean=[0.5] * 3, image_std=[0.5] * 3)
    W = working_image(tabletop_scene(seed=3))
    crop = W.crop(crop_region((100, 120, 180, 200)))
    for img in (W, crop):
        ref = proc(images=img, return_tensors="pt")["pixel_values"][0]
        assert torch.equal(ref, siglip_pixels(img))


def test_working_image_is_top_left_square():
    img = Image.new("RGB", (640, 480), (0, 0, 0))
    img.paste((255, 0, 0), (480, 0, 640, 480))  # right strip outside the top-left square
    W = working_image(img)
    assert W.size == (416, 416) and max(np.asarray(W)[..., 0].ravel()) == 0


# --- tokenizer ----------------------------------------------------------------------------------
def test_small_tokenizer_has_real_paligemma_ids():
    tok = build_tokenizer(PRESETS["small"])
    ids = {s: tok.token_to_id(s) for s in ("<pad>", "<eos>", "<bos>", "<unk>", "\n", "<loc0000>", "<loc1023>",
                                            "<seg000>", "<seg127>", "<image>", "<action>")}
    assert ids == {"<pad>": 0, "<eos>": 1, "<bos>": 2, "<unk>": 3, "\n": 108, "<loc0000>": 256000,
                   "<loc1023>": 257023, "<seg000>": 257024, "<seg127>": 257151, "<image>": 257152, "<action>": 257153}
    enc = tok.encode("detect apple", add_special_tokens=False)
    assert enc.tokens == ["detect", "▁apple"]  # no dummy prefix, Gemma-style "▁"


def test_tiny_tokenizer_byte_fallback_roundtrip():
    tok = build_tokenizer(PRESETS["tiny"])
    text = "grasp the zébra mug\n"
    assert tok.decode(tok.encode(text, add_special_tokens=False).ids, skip_special_tokens=False) == text


# --- checkpoints and export ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    scene = d / "scene.png"
    tabletop_scene(seed=0).save(scene)
    return d, scene


def _ckpt(work, head, seed):
    d, _ = work
    out = d / f"ck-{head}-{seed}"
    if not out.exists():
        write_checkpoint(out, "tiny", head, seed, demo=True, layout="graspd")
    return out


def _objects():
    return ["cup", "blue box", "cutting board"]


@pytest.mark.parametrize("head,seed", [("mlp", 0), ("lm", 102), ("mlp", 7)])
def test_export_parity_token_for_token(work, head, seed):
    d, scene = work
    ck = _ckpt(work, head, seed)
    pkg = d / f"pkg-{head}-{seed}"
    manifest = export(ck, pkg, head=head)
    assert manifest["head"] == head and "grasp" not in manifest["files"]
    # MLP packages carry turn 2 as a second method of decoder.pt, over the same weights.
    assert hasattr(torch.jit.load(str(pkg / "decoder.pt")), "grasp") == (head == "mlp")
    if head == "mlp":  # the unbiased turn 2 the runtime calls equals the biased one with zeros
        dec, D, L = torch.jit.load(str(pkg / "decoder.pt")), manifest["hidden_size"], 9
        e, pos, where = torch.randn(1, L, D) * 0.1, torch.arange(1, L + 1)[None], torch.tensor([3, 5, 8])
        assert torch.equal(dec.grasp_visible(e, pos, where), dec.grasp(e, pos, torch.zeros(1, 1, L, L), where))
    # Every tanh-GELU, RMSNorm and rotary step is graspd's op (the runtime's own kernels), none is left
    # to ATen.
    assert manifest["custom_ops"] == ["graspd::gelu_tanh", "graspd::rms_norm", "graspd::rope"]
    for name in ("encode_images.pt", "decoder.pt"):
        mod = torch.jit.load(str(pkg / name))
        methods = ("forward", "next_token", "next_token_visible", "grasp", "grasp_visible")
        code = "".join(getattr(mod, m).code for m in methods if hasattr(mod, m))
        # (the action head's exact erf GELU is not the tanh one, and stays ATen's)
        assert "ops.graspd.gelu_tanh" in code and 'approximate="tanh"' not in code, name
        for op, aten in (("rms_norm", "rsqrt"), ("rope", "torch.neg")):  # SigLIP has neither
            assert (f"ops.graspd.{op}" in code) == (name == "decoder.pt") and aten not in code, (name, op)
    ref = HFRunner(load_checkpoint(ck), "prefix_bidirectional")
    ts = TorchScriptRunner(pkg)
    for obj in _objects():
        rep = compare(run_query(ref, scene, obj), run_query(ts, scene, obj))
        assert all(v for k, v in rep.items() if k.endswith("_equal")), rep
        # Logits are ~10-30 in size and the pruned last layer rounds differently (GEMM blocking):
        # up to ~1.5e-5 measured; features and actions stay within 1e-5.
        assert all(v < (5e-5 if k.endswith("logits") else 1e-5) for k, v in rep.items() if k.startswith("max_abs_diff")), rep


def test_comparison_is_not_vacuous(work):
    """A package with the attention soft-cap baked in must differ from the no-soft-cap reference,
    and the causal mask must change the logits: the parity check can fail."""
    d, scene = work
    ck = _ckpt(work, "mlp", 0)
    pkg = d / "pkg-softcap"
    export(ck, pkg, attn_softcap=5.0, attention="eager")
    ref = run_query(HFRunner(load_checkpoint(ck), "prefix_bidirectional"), scene, "cup")
    got = run_query(TorchScriptRunner(pkg), scene, "cup")
    assert compare(ref, got)["max_abs_diff_turn1_step_logits"] > 1e-3  # 20x the parity tolerance
    causal = run_query(HFRunner(load_checkpoint(ck), "causal"), scene, "cup")
    assert (causal.tensors["turn1_step_logits"][0] - ref.tensors["turn1_step_logits"][0]).abs().max() > 1e-4


def test_image_changes_the_output(work):
    _, scene = work
    ref = HFRunner(load_checkpoint(_ckpt(work, "mlp", 0)), "prefix_bidirectional")
    a = run_query(ref, scene, "cup").tensors["turn1_step_logits"][0]
    b = run_query(ref, tabletop_scene(seed=5, cup_at=(0.7, 0.3)), "cup").tensors["turn1_step_logits"][0]
    assert (a - b).abs().max() > 1e-3


def test_tied_and_sharded_checkpoint_like_the_release(work):
    """The released checkpoint has no lm_head.weight (tied) and may be sharded: both must load."""
    d, scene = work
    src = _ckpt(work, "lm", 102)
    ck = d / "ck-tied-sharded"
    ck.mkdir(exist_ok=True)
    for f in ("config.json", "tokenizer.json"):
        shutil.copyfile(src / f, ck / f)
    w = load_file(str(src / "model.safetensors"))
    del w["language_model.lm_head.weight"]
    keys = sorted(w)
    shards = {"model-00001-of-00002.safetensors": keys[: len(keys) // 2],
              "model-00002-of-00002.safetensors": keys[len(keys) // 2:]}
    weight_map = {}
    for name, ks in shards.items():
        save_file({k: w[k] for k in ks}, str(ck / name))
        weight_map.update({k: name for k in ks})
    (ck / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    m = load_checkpoint(ck)
    assert m.tied_head and m.lm.lm_head.weight.data_ptr() == m.lm.model.embed_tokens.weight.data_ptr()
    pkg = d / "pkg-tied"
    export(ck, pkg)
    rep = compare(run_query(HFRunner(m, "prefix_bidirectional"), scene, "cup"),
                  run_query(TorchScriptRunner(pkg), scene, "cup"))
    assert all(v for k, v in rep.items() if k.endswith("_equal")), rep


def test_int8_package_matches_quantized_reference(work):
    d, scene = work
    ck = _ckpt(work, "mlp", 0)
    pkg = d / "pkg-int8"
    manifest = export(ck, pkg, quantize="int8")
    assert manifest["quantization"] == "dynamic_int8"
    ref = HFRunner(prepare_model(ck, "fp32", None, None, "int8"), "prefix_bidirectional")
    rep = compare(run_query(ref, scene, "cup"), run_query(TorchScriptRunner(pkg), scene, "cup"))
    assert all(v for k, v in rep.items() if k.endswith("_equal")), rep


def test_int8_package_stores_the_embedding_as_int8_rows(work):
    """The released table is 257216 x 2304: in fp32 it was 2.37 of the int8 3B package's 5.4 GB.
    As int8 rows it is a quarter of that, each row within half a step of the checkpoint's, and
    the package's lookup gives the dequantized rows the reference runs on, bit for bit."""
    d, _ = work
    ck = _ckpt(work, "mlp", 0)
    pkg = d / "pkg-int8-emb"
    assert export(ck, pkg, quantize="int8")["embedding"] == "int8_rows"
    fp32 = load_checkpoint(ck).lm.model.embed_tokens.weight.detach()
    V, D = fp32.shape
    runner = TorchScriptRunner(pkg)
    assert runner.manifest["files"]["embed_rows"] == "embed_rows.i8"
    assert (pkg / "embed_rows.i8").stat().st_size == V * D  # the raw rows, mapped at load
    assert (pkg / "embed_tokens.pt").stat().st_size < 4 * V + 200_000  # the scales, not the rows
    ids = torch.tensor([[0, 1, 2, V // 2, V - 1]])
    rows = runner.embed(ids)[0]
    step = fp32[ids[0]].abs().amax(1, keepdim=True) / 127
    assert rows.dtype == torch.float32 and bool(((rows - fp32[ids[0]]).abs() <= step / 2 + 1e-7).all())
    ref = prepare_model(ck, "fp32", None, None, "int8").lm.model.embed_tokens.weight.detach()
    assert torch.equal(rows, ref[ids[0]])


def _whole_model_int8(ck, keep_float=(), tokenizer=None):
    """The int8 model as it was made before streaming: the whole fp32 model, then quantize_dynamic."""
    from torch.ao.quantization import default_dynamic_qconfig, quantize_dynamic

    m = load_checkpoint(ck, tokenizer_dir=tokenizer)
    for name in ("vision", "projector", "lm", "action_head"):
        mod = getattr(m, name)
        if mod is None:
            continue
        spec = {n: default_dynamic_qconfig for n, sub in mod.named_modules()
                if n and isinstance(sub, torch.nn.Linear) and not any(k in n for k in keep_float)}
        setattr(m, name, quantize_dynamic(mod, spec, dtype=torch.qint8, inplace=True))
    return m


def _int8_layers(m):
    from torch.ao.nn.quantized.dynamic import Linear as Int8Linear

    out = {}
    for name in ("vision", "projector", "lm", "action_head"):
        for n, sub in (getattr(m, name).named_modules() if getattr(m, name) is not None else []):
            if isinstance(sub, Int8Linear):
                w, b = sub._weight_bias()
                out[f"{name}.{n}"] = (w.int_repr(), w.q_scale(), w.q_zero_point(), b)
    return out


@pytest.mark.parametrize("layout,keep_float", [("graspd", ()), ("official", ()), ("graspd", ("down_proj",))])
def test_streaming_int8_is_the_whole_model_quantization(work, layout, keep_float):
    """The int8 export quantizes each Linear as it loads (the fp32 3B never exists whole): the
    same int8 layers, bit for bit, as quantize_dynamic on the whole fp32 model, the tied head's
    copy (official layout) included; a layer kept float stays fp32 in both."""
    d, _ = work
    ck = d / f"ck-stream-{layout}"
    if not ck.exists():
        write_checkpoint(ck, "tiny", "mlp", 3, demo=True, layout=layout)
    tok = d / f"ck-stream-{layout}-tokenizer" if layout == "official" else None
    m = prepare_model(ck, "fp32", None, None, "int8", tokenizer=tok, keep_float=keep_float)
    ref = _whole_model_int8(ck, keep_float, tok)
    got, want = _int8_layers(m), _int8_layers(ref)
    assert got.keys() == want.keys() and len(got) > 10
    assert ("lm.lm_head" in got) and (not keep_float or not any("down_proj" in k for k in got))
    for k in want:
        (gq, gs, gz, gb), (wq, ws, wz, wb) = got[k], want[k]
        assert torch.equal(gq, wq) and gs == ws and gz == wz, k
        assert (gb is None and wb is None) or torch.equal(gb, wb), k
    if layout == "official":
        assert m.tied_head
    for name in ("vision", "projector", "lm", "action_head"):  # the float tensors too
        sd, ref_sd = getattr(m, name).state_dict(), getattr(ref, name).state_dict()
        floats = [k for k, v in ref_sd.items() if isinstance(v, torch.Tensor) and v.is_floating_point()
                  and "embed_tokens" not in k]  # prepare_model rounds the embedding to int8 rows
        assert floats and all(torch.equal(sd[k], ref_sd[k]) for k in floats), name


def test_int8_package_can_keep_named_layers_float(work):
    """--keep-float down_proj: every Linear is int8 but the decoder's down_proj, in the reference
    as in the package (parity), and the manifest says which were kept."""
    d, scene = work
    ck = _ckpt(work, "mlp", 0)
    pkg = d / "pkg-int8-kf"
    manifest = export(ck, pkg, quantize="int8", keep_float=("down_proj",))
    assert manifest["int8_float_layers"] == ["down_proj"]
    m = prepare_model(ck, "fp32", None, None, "int8", keep_float=("down_proj",))
    from torch.ao.nn.quantized.dynamic import Linear as Int8Linear
    int8 = {n: isinstance(x, Int8Linear) for n, x in m.lm.named_modules() if n.endswith(("down_proj", "up_proj"))}
    assert int8 and not any(v for n, v in int8.items() if n.endswith("down_proj"))
    assert all(v for n, v in int8.items() if n.endswith("up_proj"))
    rep = compare(run_query(HFRunner(m, "prefix_bidirectional"), scene, "cup"),
                  run_query(TorchScriptRunner(pkg), scene, "cup"))
    assert all(v for k, v in rep.items() if k.endswith("_equal")), rep


def test_export_keeps_the_manifest_unverified_until_parity_passes(work, monkeypatch):
    """graspd loads a package by its manifest.json: export writes it only once the parity check has
    passed, so a check that is killed (the 3B one was OOM-killed) or fails leaves nothing loadable,
    and a re-export removes the older package's manifest first."""
    from vcot import export as ex

    d, _ = work
    pkg = d / "pkg-cli"
    pkg.mkdir()
    (pkg / ex.MANIFEST).write_text("{}")  # an older export's
    argv = ["--checkpoint", str(_ckpt(work, "mlp", 0)), "--out", str(pkg)]

    def killed(*a, **k):
        assert not (pkg / ex.MANIFEST).exists() and (pkg / ex.UNVERIFIED_MANIFEST).exists()
        raise MemoryError("killed in the parity check")

    monkeypatch.setattr(ex, "verify", killed)
    with pytest.raises(MemoryError):
        ex.main(argv)
    assert not (pkg / ex.MANIFEST).exists()
    monkeypatch.setattr(ex, "verify", lambda *a, **k: {"box_equal": False})
    with pytest.raises(SystemExit, match="PARITY FAILURE"):
        ex.main(argv)
    assert not (pkg / ex.MANIFEST).exists()
    monkeypatch.undo()
    ex.main(argv)  # the real check passes
    assert (pkg / ex.MANIFEST).exists() and not (pkg / ex.UNVERIFIED_MANIFEST).exists()
    assert TorchScriptRunner(pkg).manifest["head"] == "mlp"


def test_a_box_wins_over_eos_by_its_total_probability():
    """box_or_eos_token, with the cases of the Rust runtime's unit test (src/model/torch/infer.rs)."""
    from vcot.common import TokenIds, box_or_eos_token

    ids = TokenIds(0, 1, 2, 3, 38, 39, 10, 20)
    logits = torch.full((40,), -10.0)
    logits[1] = 2.0
    logits[10:30] = 0.5  # 20 e^0.5 = 33.0 > e^2 = 7.39: a box, its first (tied) <loc>
    assert box_or_eos_token(logits, ids) == 10
    logits[17] = 0.6
    assert box_or_eos_token(logits, ids) == 17
    logits[10:30] = -1.0  # 20 e^-1 = 7.36 < 7.39: no box
    assert box_or_eos_token(logits, ids) == 1


def test_the_bf16_greedy_head_soft_caps_in_bf16_as_hf_does():
    """A trained model's bf16 package picked <loc> 1910 where HF picked 1907: HF soft-caps the bf16
    logits in bf16, where tanh's rounded output tied the two (argmax: the first), and the head
    soft-capped in f32, where they stay apart. The head now rounds as HF does."""
    from vcot.export import PlainGreedyHead, _soft_cap

    cap, D = 30.0, 4
    # Two logits bf16 keeps apart, whose bf16 soft-caps tie and whose f32 soft-caps do not.
    pair = None
    for i in range(1, 400):
        a = torch.tensor([40.0, 40.0 + 0.125 * i], dtype=torch.bfloat16)
        if a[0] != a[1] and _soft_cap(a, cap)[0] == _soft_cap(a, cap)[1] and \
                _soft_cap(a.float(), cap)[1] > _soft_cap(a.float(), cap)[0]:
            pair = a
            break
    assert pair is not None
    lin = torch.nn.Linear(D, 2, bias=False).to(torch.bfloat16)
    with torch.no_grad():
        lin.weight.zero_()
        lin.weight[:, 0] = pair  # h = e0 reads column 0
    h = torch.zeros(1, D, dtype=torch.bfloat16)
    h[0, 0] = 1.0
    head = torch.jit.script(PlainGreedyHead(lin, cap))
    hf = int(_soft_cap(lin(h)[0], cap).float().argmax())  # Gemma2's logits path in bf16
    assert hf == 0 and head(h).tolist() == [0, 2]


def test_bf16_package_matches_bf16_reference(work):
    d, scene = work
    ck = _ckpt(work, "mlp", 0)
    pkg = d / "pkg-bf16"
    export(ck, pkg, dtype_name="bf16")
    ref = HFRunner(load_checkpoint(ck, torch.bfloat16), "prefix_bidirectional")
    rep = compare(run_query(ref, scene, "cup"), run_query(TorchScriptRunner(pkg), scene, "cup"))
    assert all(v for k, v in rep.items() if k.endswith("_equal")), rep


@pytest.mark.parametrize("mask", ["prefix_bidirectional", "causal"])
def test_bf16_decoder_is_bit_equal_to_hf_step_by_step(work, monkeypatch, mask):
    """The bf16 3B package failed its parity check (turn 1's logits up to 0.4375 apart, tokens
    changed): at a one-token step HF's SDPA path packs the query's grouped heads (pack_gqa, n_rep
    rows per KV head) and the traced decoder did not, and the CPU flash-attention kernel rounds
    the two shapes differently (one call in ~20 with the 3B's heads, 1 in 3-5 here). Eight
    layers, 16 heads over 4 KV heads of 256 (n_rep 4) and several decode steps make it show at
    once: every layer's K/V cache and every step's logits must be HF's bf16 forward's, bit for
    bit, through the methods the runtime calls (next_token_visible for a prefix-bidirectional
    prompt and the steps, next_token for a causal prompt)."""
    import dataclasses

    from transformers import DynamicCache

    d, _ = work
    monkeypatch.setitem(PRESETS, "gqa4", dataclasses.replace(
        PRESETS["tiny"], text_layers=8, text_heads=16, text_kv_heads=4, head_dim=256))
    ck, pkg = d / "ck-gqa4", d / "pkg-gqa4-bf16"
    if not ck.exists():
        write_checkpoint(ck, "gqa4", "lm", 0, demo=True, layout="graspd")
    if not (pkg / "manifest.json").exists():
        export(ck, pkg, dtype_name="bf16")
    m = load_checkpoint(ck, torch.bfloat16)
    dec = torch.jit.load(str(pkg / "decoder.pt"))
    W = m.lm.model.embed_tokens.weight
    NL, Hkv, hd = 8, 4, 256
    g = torch.Generator().manual_seed(0)
    for query in range(3):
        L = 37 + 11 * query  # prefill: the last row in a q block of several rows, as HF runs it
        e = torch.nn.functional.embedding(torch.randint(0, W.shape[0], (1, L), generator=g), W)
        pos, past, P = torch.arange(1, L + 1)[None], torch.zeros(NL, 1, Hkv, 0, hd), 0
        pk = pv = past
        cache = DynamicCache(config=m.lm.config)
        for step in range(6):
            T = e.shape[1]
            with torch.no_grad():
                out = m.lm(inputs_embeds=e * m.normalizer(), position_ids=pos, cache=cache, use_cache=True,
                           attention_mask={lt: attn_bias(T, P, L, mask, torch.bfloat16)
                                           for lt in set(m.lm.config.layer_types)}, logits_to_keep=1)
                b32 = attn_bias(T, P, L, mask, torch.float32)
                logits, k, v = dec(e.float(), pos, b32, pk, pv)
                if mask == "prefix_bidirectional" or step > 0:  # as TorchScriptRunner and graspd call it
                    tok, k2, v2 = dec.next_token_visible(e.float(), pos, pk, pv)
                else:
                    tok, k2, v2 = dec.next_token(e.float(), pos, b32, pk, pv)
            cache, ref = out.cache, out.logits[0, -1].float()
            where = f"query {query} step {step}"
            for i in range(NL):
                assert torch.equal(cache.layers[i].keys.float(), k2[i]), f"{where}: layer {i} keys"
                assert torch.equal(cache.layers[i].values.float(), v2[i]), f"{where}: layer {i} values"
            assert torch.equal(k, k2) and torch.equal(v, v2), where
            assert torch.equal(ref, logits[0]), f"{where}: max |d logit| {float((ref - logits[0]).abs().max())}"
            assert int(tok[0]) == int(ref.argmax()), where
            nxt, P = int(ref.argmax()), P + T
            pk, pv = k2, v2
            e, pos = torch.nn.functional.embedding(torch.tensor([[nxt]]), W), torch.tensor([[P + 1]])


def test_head_override_and_missing_head_weights(work):
    d, _ = work
    ck = _ckpt(work, "lm", 102)
    with pytest.raises(ValueError, match="no action_head"):
        load_checkpoint(ck, head_override="mlp")
    assert load_checkpoint(_ckpt(work, "mlp", 0), head_override="lm").head == "lm"


# --- dataset ------------------------------------------------------------------------------------
def test_dataset_roundtrip(tmp_path):
    n = generate(tmp_path, scenes=3, seed=1)
    rows = [l.split(",") for l in (tmp_path / "split" / "test.csv").read_text().splitlines()]
    assert len(rows) == n and all(len(r) == 3 for r in rows)
    convert(tmp_path, tmp_path / "labels.jsonl", None)
    first = (tmp_path / "labels.jsonl").read_bytes()
    convert(tmp_path, tmp_path / "labels.jsonl", None)
    assert (tmp_path / "labels.jsonl").read_bytes() == first  # idempotent
    recs = [json.loads(l) for l in first.decode().splitlines()]
    assert len(recs) == n
    for r in recs:
        m = np.load(tmp_path / "mask" / f"{r['id']}.npy")
        ys, xs = np.nonzero(m)
        assert r["bbox"] == [xs.min(), ys.min(), xs.max(), ys.max()] and r["mask_pixels"] >= 400
        g = torch.load(tmp_path / "grasp_label_positive" / f"{r['id']}.pt")
        assert np.allclose(np.asarray(r["grasps"]), g.numpy(), atol=1e-5)
        assert (tmp_path / r["image"]).exists()


# --- the released checkpoint's config (spec §11), without its 6 GB of weights ---------------------
REAL_CONFIG = {
    "model_type": "paligemma", "architectures": ["GraspLlmForConditionalGeneration"], "_vocab_size": 257154,
    "_attn_implementation": "flash_attention_2", "bos_token_id": 2, "eos_token_id": 1, "pad_token_id": 0,
    "image_token_index": 257152, "dummy_action_token_index": 257153, "projection_dim": 2304,
    "torch_dtype": "bfloat16",
    "text_config": {"model_type": "gemma2", "hidden_size": 2304, "intermediate_size": 9216, "num_hidden_layers": 26,
                    "num_attention_heads": 8, "num_key_value_heads": 4, "query_pre_attn_scalar": 256,
                    "attn_logit_softcapping": 50.0, "final_logit_softcapping": 30.0,
                    "hidden_activation": "gelu_pytorch_tanh", "sliding_window": 4096,
                    "cache_implementation": "hybrid", "eos_token_id": [1, 107], "vocab_size": 257216,
                    "num_image_tokens": 256, "_attn_implementation": "flash_attention_2"},
    "vision_config": {"model_type": "siglip_vision_model", "hidden_size": 1152, "intermediate_size": 4304,
                      "num_hidden_layers": 27, "num_attention_heads": 16, "patch_size": 14, "num_positions": 256,
                      "num_image_tokens": 256, "projection_dim": 2304, "vision_use_head": False},
}


def test_real_config_builds_the_3b_shapes_and_key_names(work):
    """Meta-device build from the released config: dims per spec §6.1 and the same key names as
    our generated checkpoints (so a real model.safetensors maps onto the modules)."""
    import torch.nn as nn
    from transformers import Gemma2ForCausalLM, SiglipVisionModel

    from vcot.common import ActionHead, text_config_from, vision_config_from

    tc, vc = text_config_from(REAL_CONFIG, None), vision_config_from(REAL_CONFIG)
    assert (tc.head_dim, tc.rms_norm_eps, tc.attn_logit_softcapping, vc.image_size) == (256, 1e-6, None, 224)
    with torch.device("meta"):
        parts = {"image_encoder.vision_model.": SiglipVisionModel(vc),
                 "image_projector.linear.": nn.Linear(1152, 2304),
                 "language_model.": Gemma2ForCausalLM(tc), "action_head.": ActionHead(2304)}
    shapes = {p + k: tuple(v.shape) for p, m in parts.items() for k, v in m.state_dict().items()}
    n = sum(int(np.prod(s)) for k, s in shapes.items() if k != "language_model.lm_head.weight")  # tied
    assert 3.02e9 < n < 3.05e9, n  # spec §6.1: ~3.033 B
    assert shapes["language_model.model.layers.25.self_attn.k_proj.weight"] == (1024, 2304)
    assert shapes["action_head.model.mlp_resnet_blocks.0.ffn.1.weight"] == (256, 256)
    generated = set(load_file(str(_ckpt(work, "mlp", 0) / "model.safetensors")))
    strip = lambda k: ".".join(p for p in k.split(".") if not p.isdigit())  # noqa: E731 - layer indices differ
    assert {strip(k) for k in generated} == {strip(k) for k in shapes}


def _capped_argmax(h, w, cap):
    logits = torch.nn.functional.linear(h, w)[0]
    return int(torch.argmax(torch.tanh(logits / cap) * cap))


@pytest.mark.parametrize("V", [5003, 4096, 64, 63])
def test_screen_threshold_rows_are_nonzeros_rows(V):
    """The screen's block-wise row selection is nonzero(approx >= t), for any threshold and for
    vocabularies that are or are not a whole number of 64-row blocks."""
    from vcot.export import ScreenedGreedyHead

    g = torch.Generator().manual_seed(V)
    lin = torch.nn.Linear(8, V, bias=False).requires_grad_(False)
    lin.weight.copy_(torch.randn(V, 8, generator=g))
    head = ScreenedGreedyHead(lin, None)
    approx = torch.randn(V, generator=g)
    approx[V // 2] = approx[V // 3]  # equal values at the threshold are kept
    for t in [float(approx.max()) + 1, float(approx.max()), float(approx[V // 3]), 0.0, float(approx.min()), -1e9]:
        t = torch.tensor(t)
        assert torch.equal(head._at_least(approx, t), torch.nonzero(approx >= t).squeeze(1)), float(t)


@pytest.mark.parametrize("V,D", [(5003, 64), (2053, 2304)])  # V not a multiple of the 64-row block
def test_screened_head_is_the_exact_argmax(V, D):
    """ScreenedGreedyHead (fp32 packages' next_token) must give the full head's argmax: random
    states at many scales, near-ties below int8 resolution, exact ties (first index wins), a
    saturated soft-cap, non-finite and all-zero input; and its error bound must hold row by row
    (D = 2304, the 3B model's width, takes the int32 sums past 2^24, where f32 conversion rounds)."""
    from vcot.export import ScreenedGreedyHead

    g = torch.Generator().manual_seed(3)
    cap = 30.0
    w = torch.randn(V, D, generator=g) * (0.4 / D ** 0.5)
    w[V - 1000] = w[17] * (1 + 1e-6)  # a near-tie far below int8 resolution
    w[V - 999] = w[17]  # an exact tie: the first index must win
    w[40] = 0.0  # an all-zero row (its scale must not divide by zero)
    lin = torch.nn.Linear(D, V, bias=False).requires_grad_(False)
    lin.weight.copy_(w)
    head = torch.jit.script(ScreenedGreedyHead(lin, cap))
    worst, certified = 0.0, 0
    for i in range(300 if D < 1000 else 60):
        h = torch.randn(1, D, generator=g) * (0.1 + 0.2 * (i % 40))
        if i % 5 == 4:  # Gemma-like outlier channels
            h[0, :3] *= 50.0
        if i % 3 == 0:  # aim at the tied rows
            h = h * 0.1 + w[17][None] * (20 + i % 50) * D ** 0.5 / 8
        tok, rows = (int(v) for v in head(h))
        assert tok == _capped_argmax(h, w, cap), i
        assert 1 <= rows <= V
        certified += rows < V
        exact = torch.nn.functional.linear(h, w)[0]
        for passes in (1, 2):
            approx, X, Y = head.screen(h[0], passes)
            err = (exact - approx).abs()
            worst = max(worst, float((err / (head.c * X + head.d * Y)).max()))
    assert worst < 1.0, worst  # the bound is rigorous
    assert certified > 0  # and not vacuous: some states skip the full head
    assert int(head(w[17][None] * 400.0 * D ** 0.5)[0]) == 17  # far into the soft-cap: full-head fallback
    assert int(head(torch.full((1, D), float("nan")))[0]) == -1
    assert int(head(torch.zeros(1, D))[0]) == 0  # every logit 0: the first row


def test_soft_capped_argmax_is_the_capped_argmax():
    """_soft_capped_argmax (the greedy heads' last step) against argmax over every capped logit:
    spreads from tiny to saturated, ties within fp32 rounding of the top, exact ties, no cap."""
    from vcot.export import _soft_cap, _soft_capped_argmax

    g = torch.Generator().manual_seed(9)
    for i in range(400):
        cap = 0.0 if i % 10 == 0 else 30.0
        x = torch.randn(20011, generator=g) * (0.01 + 0.5 * (i % 200))
        top = int(x.argmax())
        if i % 4 == 1:  # rows just below the top: distinct before capping, tied after it far up
            x[top // 2] = torch.nextafter(x[top], torch.tensor(-1e30))
            x[top // 3] = x[top] * (1 - 1e-5)
        if i % 4 == 2:  # an exact tie before the top: the first index must win
            x[top // 2] = x[top]
        if i % 8 == 3:  # all far below -3x the cap: capping merges rows far from the top
            x -= 1000.0
        want = int(_soft_cap(x, cap).argmax())
        assert int(_soft_capped_argmax(x, cap, x.max())) == want, i


@pytest.mark.parametrize("quantize", [None, "int8"])
def test_next_token_matches_the_full_head_in_a_package(work, quantize):
    """decoder.next_token against decoder.forward's full logits, prefill and cached steps: the
    screened head (fp32) and the plain one (int8)."""
    d, _ = work
    pkg = d / f"pkg-next-token-{quantize}"
    manifest = export(_ckpt(work, "lm", 102), pkg, quantize=quantize)
    dec = torch.jit.load(str(pkg / "decoder.pt"))
    D, NL = manifest["hidden_size"], manifest["num_layers"]
    empty = torch.zeros(NL, 1, manifest["num_kv_heads"], 0, manifest["head_dim"])
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for i in range(60):
            T = 1 + i % 7
            e = torch.randn(1, T, D, generator=g) * (0.05 + 0.15 * (i % 9))
            args = (e, torch.arange(1, T + 1)[None], torch.zeros(1, 1, T, T), empty, empty)
            logits, k, v = dec(*args)
            tok, k2, v2 = dec.next_token(*args)
            assert int(tok[0]) == int(torch.argmax(logits[0])), i
            assert torch.equal(k, k2) and torch.equal(v, v2)
            # No bias at all is the same as an all-zero one, bit for bit (what the runtime calls).
            tok3, k3, v3 = dec.next_token_visible(args[0], args[1], empty, empty)
            assert torch.equal(tok, tok3) and torch.equal(k, k3) and torch.equal(v, v3), i
            step = (torch.randn(1, 1, D, generator=g) * 0.3, torch.tensor([[T + 1]]), torch.zeros(1, 1, 1, T + 1), k, v)
            assert int(dec.next_token(*step)[0][0]) == int(torch.argmax(dec(*step)[0][0]))
            assert torch.equal(dec.next_token_visible(step[0], step[1], k, v)[0], dec.next_token(*step)[0])


def test_reference_serve_answers_one_query_per_line(work):
    """reference.py --serve (what benches/vcot.rs interleaves with its own queries): a ready line,
    then one JSON line of timings per input line, and a clean exit at end of input."""
    import subprocess

    d, scene = work
    ckpt = _ckpt(work, "mlp", 0)
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve().parents[1] / "reference.py"), "--checkpoint", str(ckpt),
         "--image", str(scene), "--object", "cup", "--serve"],
        input="go\ngo\n", capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert lines[0]["ready"] is True and len(lines) == 3
    for r in lines[1:]:  # a refused query stops early: its timings end where it stopped
        assert isinstance(r["ok"], bool) and r["timings_ms"]["encode_w"] > 0.0
        assert not r["ok"] or r["timings_ms"]["total"] > 0.0


def test_int8_engine_is_onednn_only_with_vnni_or_amx(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text("flags\t\t: fpu sse2 avx2 avx512f avx512bw\n")
    assert not common.cpu_has_int8_dot(info)
    for flag in ("avx512_vnni", "avx_vnni", "amx_int8"):
        info.write_text(f"flags\t\t: fpu avx2 {flag} avx512f\n")
        assert common.cpu_has_int8_dot(info), flag
    assert not common.cpu_has_int8_dot(tmp_path / "missing")

    monkeypatch.setattr(common, "cpu_has_int8_dot", lambda: False)
    assert common.resolve_quant_engine(None, "int8") == "x86"
    assert common.resolve_quant_engine("onednn", "int8") == "onednn"  # asked for: kept
    monkeypatch.setattr(common, "cpu_has_int8_dot", lambda: True)
    want = "onednn" if "onednn" in torch.backends.quantized.supported_engines else "x86"
    assert common.resolve_quant_engine(None, "int8") == want
    assert common.resolve_quant_engine(None, None) == "x86"  # fp32: the screen packs for fbgemm


def test_int8_ceiling_profiles_the_packages_linear_layers(work):
    """models/int8_ceiling.py finds the package's own Linear shapes (tiny: vision 32/64, text
    64/128 over 2 KV heads of 16) and gives a bound no larger than free Linear layers allow."""
    from vcot.int8_ceiling import measure

    d, scene = work
    pkg = d / "pkg-ceiling"
    export(_ckpt(work, "mlp", 0), pkg, head="mlp")
    res = measure(pkg, Image.open(scene), "cup", queries=1, iters=2)
    kn = {(s["k"], s["n"]) for s in res["shapes"]}
    assert {(32, 32), (32, 64), (64, 32), (64, 64), (64, 128), (128, 64)} <= kn, kn
    assert all(s["m"] in (1, 22, 256) or s["m"] > 256 for s in res["shapes"]), res["shapes"]
    assert 0.0 < res["linear_share"] < 1.0 and res["int8_linear_speedup"] > 0.0
    assert res["bound"] <= res["bound_free_linear"] and res["engine"] in torch.backends.quantized.supported_engines
