"""The benchmark scripts run to their headline line (small sizes; their figures are not asserted: benchmarks print
measured ratios, tests do not time anything)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_benchmark(script: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_offline_throughput_reads_the_buffer_of_the_one_label_rule_it_trains():
    out = run_benchmark("offline_throughput.py", "--repeats", "1", "--steps", "3", "--episodes-per-subset", "6")
    assert re.search(r"^ram_over_memmap_bce_step: \d+\.\d\d$", out, re.M)
    assert re.search(r"offline_train_seconds: \d+\.\d\d\s*$", out)


def test_prefix_reuse_plays_the_shipped_agent_with_the_options_it_was_trained_for():
    out = run_benchmark("prefix_reuse.py", "--agent", "shipped", "--batch", "2", "--steps", "3",
                        "--episode-steps", "2")  # fmt: skip
    assert re.search(r"trained agent .*shipped \(lean prompt\), B = 2", out)
    assert re.search(r"^prefix_reuse_speedup_b2: \d+\.\d\d$", out, re.M)


def test_dagger_lockstep_times_a_chunk_both_ways_with_the_shipped_agent():
    out = run_benchmark("dagger_lockstep.py", "--steps", "2", "--batch", "2")
    assert re.search(r"share 0\.5, 16 rows a chunk: [\d.]+ s one episode at a time, [\d.]+ s 2 in lockstep", out)
    assert re.search(r"^dagger_lockstep_speedup: \d+\.\d\d$", out, re.M)
