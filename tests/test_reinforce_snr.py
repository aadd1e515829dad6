"""The gradient-agreement figures of benchmarks/reinforce_snr.py on gradients whose signal is known."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from reinforce_snr import agreement  # noqa: E402


def test_pure_noise_reads_as_no_signal():
    grads = torch.randn(40, 2000, generator=torch.Generator().manual_seed(0))
    cos, snr = agreement(grads)
    assert abs(cos) < 0.01
    assert snr < 0.05  # the naive ‖ḡ‖ / noise would read 1/√40 ≈ 0.16 here


def test_a_shared_direction_reads_as_signal():
    generator = torch.Generator().manual_seed(0)
    direction = torch.randn(2000, generator=generator)
    noise = torch.randn(40, 2000, generator=generator)
    # ‖E g‖ = ‖direction‖ and tr Var g = ‖direction‖² as well: snr 1, cosine 1 / (1 + 1) between two batches.
    cos, snr = agreement(direction + noise)
    assert abs(snr - 1.0) < 0.1 and abs(cos - 0.5) < 0.05
    cos, snr = agreement(direction.expand(5, -1) + 1e-6 * noise[:5])
    assert cos > 0.999 and snr > 100
