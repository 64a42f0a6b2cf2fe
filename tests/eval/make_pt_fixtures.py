"""Regenerates the committed torch.save fixtures read by src/eval/torchfile.rs.

Run: .venv/bin/python tests/eval/make_pt_fixtures.py (from the repo root).
"""
import torch

t = torch.tensor([[0.9, 10, 20, 30, 40, 45.5], [0.5, 1, 2, 3, 4, 5]])
torch.save(t, "tests/eval/labels_f32.pt")
torch.save(t.double(), "tests/eval/labels_f64.pt")
torch.save(t.t(), "tests/eval/labels_transposed.pt")  # non-contiguous: strides matter
torch.save(torch.arange(6).view(2, 3), "tests/eval/labels_i64.pt")
