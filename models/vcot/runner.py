"""Driving an exported model package (the Rust runtime's algorithm, in Python).

`TorchScriptRunner` runs a package exactly through its TorchScript interface (export.py's
docstring), as src/model/ does. It is a `reference.Runner`: `reference.run_query` drives it, and
so `reference.py --package`, export.py's `--verify` and the fixtures compare it with `HFRunner`.
It depends only on common.py (the attention bias, the quantized engine, graspd's operators, which
must be registered before `torch.jit.load` of a package).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .common import TokenIds, attn_bias, box_or_eos_token, dtype_from_name, set_quant_engine


def load_embed_rows(path: Path, vocab: int, hidden: int) -> torch.Tensor:
    """`embed_rows.i8` mapped from the file (copy-on-write, so a read-only package loads), i8[V,D]."""
    size = path.stat().st_size
    if size != vocab * hidden:
        raise ValueError(f"{path}: {size} bytes, expected vocab_size x hidden_size = {vocab} x {hidden}")
    return torch.from_file(str(path), shared=False, size=vocab * hidden, dtype=torch.int8).view(vocab, hidden)


MANIFEST = "manifest.json"  # what graspd and this runner load; export.py writes it once verified


class TorchScriptRunner:
    """Runs a model package exactly through its TorchScript interface (mirror of the Rust runtime)."""

    def __init__(self, pkg: Path, keep_logits: bool = True, device: str | torch.device = "cpu",
                 manifest_name: str = MANIFEST) -> None:
        """keep_logits: also run the full LM head each step (for parity checks; the runtime does not).
        device: where the modules run and every input is made (a package exported with
        `--device cuda` traced its graphs there: run it on "cuda"). The outputs stay there.
        manifest_name: export's parity check reads the package before its manifest is final."""
        from tokenizers import Tokenizer

        self.keep_logits = keep_logits
        self.device = torch.device(device)
        self.manifest = json.loads((pkg / manifest_name).read_text())
        mf = self.manifest
        files = mf["files"]
        if mf.get("quant_engine"):
            set_quant_engine(mf["quant_engine"])  # before loading: int8 weights pack for it
        loc = None if self.device.type == "cpu" else self.device  # CPU: loaded exactly as before
        self.encode = torch.jit.load(str(pkg / files["encode_images"]), map_location=loc)
        self.embed_module = torch.jit.load(str(pkg / files["embed_tokens"]), map_location=loc)
        # int8 packages: the table's rows, mapped from their file, are the module's second input.
        self.embed_rows = (load_embed_rows(pkg / files["embed_rows"], mf["vocab_size"], mf["hidden_size"])
                           if "embed_rows" in files else None)
        self.decoder = torch.jit.load(str(pkg / files["decoder"]), map_location=loc)
        self.tokenizer = Tokenizer.from_file(str(pkg / files["tokenizer"]))
        t = mf["token_ids"]
        self.ids = TokenIds(t["pad"], t["eos"], t["bos"], t["newline"], t["image"], t["action"], t["loc0"], t["loc_count"],
                            t.get("grasp0"))
        self.dtype = dtype_from_name(mf["dtype"])
        self.head, self.mask = mf["head"], mf["mask"]
        self.shape = (mf["num_layers"], 1, mf["num_kv_heads"], 0, mf["head_dim"])

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        if self.embed_rows is None:
            return self.embed_module(ids)
        return self.embed_module(ids, self.embed_rows)

    @torch.no_grad()
    def encode_images(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.encode(pixel_values.to(self.device))

    def _embeds(self, ids: list[int], feats: torch.Tensor) -> torch.Tensor:
        t = torch.tensor([ids], device=self.device)
        e = self.embed(t)
        slots = (t[0] == self.ids.image).nonzero().squeeze(1)
        e[0, slots] = feats.reshape(-1, feats.shape[-1])
        return e

    @torch.no_grad()
    def greedy(self, ids: list[int], feats: torch.Tensor, n_new: int, box_or_eos: bool = False):
        L = len(ids)
        e = self._embeds(ids, feats)
        pos = torch.arange(1, L + 1, device=self.device)[None]
        # The attention bias is made only when a call takes it (a prefix_bidirectional package's
        # next_token_visible takes none): the same tensor as before, when it is used at all.
        bias_args = (L, 0)
        bias = None

        def get_bias() -> torch.Tensor:
            nonlocal bias
            if bias is None:
                bias = attn_bias(bias_args[0], bias_args[1], L, self.mask, torch.float32).to(self.device)
            return bias

        pk = pv = torch.zeros(self.shape, device=self.device)
        out, logits_all = [], []
        for step in range(n_new):
            if step > 0 or self.mask == "prefix_bidirectional":  # all visible: as the runtime calls it
                tok, nk, nv = self.decoder.next_token_visible(e, pos, pk, pv)
            else:
                tok, nk, nv = self.decoder.next_token(e, pos, get_bias(), pk, pv)
            nxt = int(tok[0])
            if nxt < 0:
                raise ValueError("the decoder produced non-finite values")
            full = None  # the full head's (logits, k, v) of this step, when it is needed
            if self.keep_logits:  # the full head too: its argmax must be next_token's token
                full = self.decoder(e, pos, get_bias(), pk, pv)
                logits = full[0]
                if int(torch.argmax(logits[0])) != nxt:
                    raise AssertionError(f"next_token gave {nxt}, the full head's argmax is {int(torch.argmax(logits[0]))}")
                logits_all.append(logits[0])
            if step == 0 and box_or_eos and nxt == self.ids.eos:
                # as the runtime: the full head decides, on the forward's own logits, k and v
                logits, nk, nv = full if full is not None else self.decoder(e, pos, get_bias(), pk, pv)
                nxt = box_or_eos_token(logits[0], self.ids)
            pk, pv = nk, nv
            out.append(nxt)
            if nxt == self.ids.eos:
                break
            P = L + step
            e = self.embed(torch.tensor([[nxt]], device=self.device))
            pos = torch.tensor([[P + 1]], device=self.device)
            bias_args, bias = (1, P), None
        return out, logits_all

    @torch.no_grad()
    def actions(self, ids: list[int], feats: torch.Tensor) -> torch.Tensor:
        L = len(ids)
        where = (torch.tensor(ids, device=self.device) == self.ids.action).nonzero().squeeze(1)
        e, pos = self._embeds(ids, feats), torch.arange(1, L + 1, device=self.device)[None]
        if self.mask == "prefix_bidirectional":  # all visible: as the runtime calls it
            a = self.decoder.grasp_visible(e, pos, where)
        else:
            a = self.decoder.grasp(e, pos, attn_bias(L, 0, L, self.mask, torch.float32).to(self.device), where)
        # The boundary is f32; a bf16 package's values are bf16 (exact), and decoding multiplies in bf16.
        return a.to(self.dtype)
