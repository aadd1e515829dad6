"""``memctrl.visualize``: learning curves from torchrl's CSV logs, the sweep plot, and the filmstrips' geometry and
greying (a discarded frame is grey, a kept one keeps its colour) for the baselines, the random control and μ."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from PIL import Image
from torchrl.record.loggers import get_logger

from memctrl.checkpoint import CheckpointError
from memctrl.factories import make_embodied_env
from memctrl.filmstrip import Episode, FilmstripLayout, Frame, grey_out, play_episode, render_filmstrip
from memctrl.heads import MemoryHead
from memctrl.plots import CURVES_SIZE, read_scalar
from memctrl.visualize import visualize

ROOT = Path(__file__).resolve().parents[1]
INSET = 4  # px trimmed off each tile's edges, where resampling meets the background
SUBSET, EPISODE = "long_horizon", 1


def _compose(output_dir: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose("toy", overrides=[f"output_dir={output_dir}", *overrides])


def _make_run(output_dir: Path, *, results: dict | None = None) -> None:
    """A toy run's outputs, cheaply: CSV logs, a head_rl that keeps everything, optionally results.json."""
    logger = get_logger("csv", logger_name=str(output_dir / "logs"), experiment_name="memctrl")
    for step in range(0, 101, 50):
        logger.log_scalar("train/offline_loss", 0.7 - step / 500, step=step)
        logger.log_scalar("train/offline_accuracy", 0.5 + step / 500, step=step)
    for iteration in range(3):
        logger.log_scalar("rollout/return", 2.0 + iteration, step=iteration)
        logger.log_scalar("rollout/keep_rate", 0.5, step=iteration)
    head = MemoryHead(_compose(output_dir).backbone.embedding_dim, hidden_dim=8)
    with torch.no_grad():  # logit +10 whatever the embedding: b = 1 at every step
        head.net[-1].weight.zero_()
        head.net[-1].bias.fill_(10.0)
    head.save_pretrained(output_dir / "heads" / "head_rl")
    if results is not None:
        (output_dir / "results.json").write_text(json.dumps(results))


def _pixels(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(np.int16)  # (H, W, 3)


def _tile(image: np.ndarray, layout: FilmstripLayout, i: int) -> np.ndarray:
    left, top, right, bottom = layout.tile_box(i)
    return image[top + INSET : bottom - INSET, left + INSET : right - INSET]


def _is_grey(tile: np.ndarray) -> bool:
    return int((tile.max(-1) - tile.min(-1)).max()) <= 2  # R == G == B up to PNG/resampling rounding


def _has_colour(tile: np.ndarray) -> bool:
    # BabyAI-EB's point of view always shows the red agent (at least 0.5% of the frame) and usually objects
    return float(((tile.max(-1) - tile.min(-1)) > 40).mean()) > 0.002


def test_read_scalar_reads_csv_logger_files_and_keeps_the_latest_rows(tmp_path):
    logger = get_logger("csv", logger_name=str(tmp_path), experiment_name="memctrl")
    for step, value in [(0, 1.0), (1, 2.0), (2, 3.0), (1, 20.0), (2, 30.0), (3, 40.0)]:  # resumed from step 1
        logger.log_scalar("train/offline_loss", value, step=step)
    steps, values = read_scalar(tmp_path, "train/offline_loss")
    assert steps.tolist() == [0, 1, 2, 3]
    assert values.tolist() == [1.0, 20.0, 30.0, 40.0]
    assert read_scalar(tmp_path, "rollout/return") is None


def test_learning_curves_and_sweep_pngs(tmp_path):
    sweep = {h: {"none": {"success": {"avg": 0.1}}, "head_rl": {"success": {"avg": s}}}
             for h, s in (("1", 0.2), ("3", 0.4), ("unlimited", 0.3))}  # fmt: skip
    _make_run(tmp_path, results={"sweep": sweep})
    written = visualize(_compose(tmp_path, "++viz.gate="))
    assert set(written) == {"learning_curves", "sweep"}
    assert written["learning_curves"] == tmp_path / "plots" / "learning_curves.png"
    assert Image.open(written["learning_curves"]).size == CURVES_SIZE
    assert Image.open(written["sweep"]).size == (720, 480)  # report.plot_sweep: 6 x 4 in at 120 dpi


def test_learning_curves_without_logs_still_draw(tmp_path):
    written = visualize(_compose(tmp_path, "++viz.gate="))
    assert set(written) == {"learning_curves"}  # no results.json: no sweep
    assert Image.open(written["learning_curves"]).size == CURVES_SIZE


def test_grey_out_is_lightened_luma():
    frame = np.full((2, 2, 3), (200, 30, 30), dtype=np.uint8)
    # 0.299·200 + 0.587·30 + 0.114·30 = 80.8, halfway to white: 167.9
    assert grey_out(frame).tolist() == np.full((2, 2, 3), 168).tolist()


def test_filmstrip_layout_wraps_and_greys_exactly_the_discarded_frames(tmp_path):
    frames = [Frame(np.full((24, 24, 3), (200, 30, 30), np.uint8), t % 3 == 0, f"turn left {t}", "ok") for t in range(13)]  # fmt: skip
    episode = Episode("head_rl", "base", 0, "go to the blue ball", True, frames)
    layout = FilmstripLayout(13)
    assert (layout.columns, layout.rows) == (10, 2)
    assert layout.size == (12 + 10 * 160 + 9 * 8 + 12, 56 + 2 * (160 + 64) + 8 + 12)
    image = _pixels(render_filmstrip(episode, tmp_path / "strip.png"))
    assert image.shape == (layout.size[1], layout.size[0], 3)
    for t, frame in enumerate(frames):
        tile = _tile(image, layout, t)
        expected = (200, 30, 30) if frame.kept else (168, 168, 168)
        assert np.abs(tile - np.array(expected)).max() <= 1, t

    short = _pixels(render_filmstrip(episode, tmp_path / "short.png", max_frames=2))
    assert short.shape[1::-1] == FilmstripLayout(2).size == (480, 56 + 160 + 64 + 12)  # at least MIN_WIDTH_PX


def test_filmstrip_of_the_no_memory_gate_is_all_grey(tmp_path):
    _make_run(tmp_path)
    cfg = _compose(tmp_path, "++viz.gate=none", f"++viz.subset={SUBSET}", f"++viz.episode={EPISODE}")
    written = visualize(cfg)
    assert written["filmstrip"] == tmp_path / "plots" / f"filmstrip_none_{SUBSET}_{EPISODE}.png"
    episode = play_episode(cfg, "none", SUBSET, EPISODE)  # the same replay: deterministic
    assert not any(frame.kept for frame in episode.frames)
    layout = FilmstripLayout(min(len(episode.frames), OmegaConf.select(cfg, "viz.max_frames", default=30)))
    image = _pixels(written["filmstrip"])
    assert image.shape[1::-1] == layout.size
    assert all(_is_grey(_tile(image, layout, t)) for t in range(layout.num_frames))


def test_filmstrip_of_the_head_keeps_colour_where_it_keeps(tmp_path):
    _make_run(tmp_path)  # head_rl keeps every step
    cfg = _compose(tmp_path)  # the viz defaults (head_rl, episode 0), whether or not the YAML has a viz block
    subset = cfg.viz.subset
    written = visualize(cfg)
    assert written["filmstrip"].name == f"filmstrip_head_rl_{subset}_0.png"
    episode = play_episode(cfg, "head_rl", subset, 0)
    assert all(frame.kept for frame in episode.frames)
    layout = FilmstripLayout(len(episode.frames))
    image = _pixels(written["filmstrip"])
    assert image.shape[1::-1] == layout.size
    assert all(_has_colour(_tile(image, layout, t)) for t in range(layout.num_frames))


def test_filmstrip_of_a_mixed_gate_greys_each_discarded_frame(tmp_path):
    cfg = _compose(tmp_path)
    episode = play_episode(cfg, "random_paper", SUBSET, EPISODE)  # no results.json: keeps with p = 0.5
    kept = [frame.kept for frame in episode.frames]
    assert any(kept) and not all(kept)
    layout = FilmstripLayout(len(kept))
    image = _pixels(render_filmstrip(episode, tmp_path / "strip.png"))
    for t, keep in enumerate(kept):
        tile = _tile(image, layout, t)
        assert (_has_colour(tile) and not _is_grey(tile)) if keep else _is_grey(tile), t


def test_episode_replay_records_the_requested_episode_and_the_env_feedback(tmp_path):
    cfg = _compose(tmp_path)
    episode = play_episode(cfg, "complete", "base", 3)
    env = make_embodied_env(cfg.env, eval_set="base", split="eval", render=True)
    env.reset(episode_index=3)
    assert episode.instruction == env.episode_language_instruction
    assert episode.frames[0].rgb.shape == (cfg.env.resolution, cfg.env.resolution, 3)
    assert all(frame.feedback.startswith("Last action") for frame in episode.frames)
    assert all(frame.kept for frame in episode.frames)


@pytest.mark.parametrize("kept_fraction", [0.0, 1.0])
def test_random_gate_keeps_at_the_heads_kept_fraction_from_results(tmp_path, kept_fraction):
    _make_run(tmp_path, results={"methods": {"head_rl": {"kept_fraction": kept_fraction}}})
    episode = play_episode(_compose(tmp_path), "random_rl", SUBSET, EPISODE, results=json.loads(
        (tmp_path / "results.json").read_text()))  # fmt: skip
    assert {frame.kept for frame in episode.frames} == {bool(kept_fraction)}


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["++viz.gate=oracle"], "choose one of .*'head_rl'"),
        (["++viz.gate=none", "++viz.subset=kitchen"], "choose one of .*'long_horizon'"),
        (["++viz.gate=none", "++viz.episode=50"], r"valid 0\.\.49"),
        (["++viz.gate=head_paper"], "missing"),  # no heads/head_paper in this run
    ],
)
def test_bad_viz_options_name_what_is_valid(tmp_path, overrides, message):
    with pytest.raises((ValueError, CheckpointError), match=message):
        visualize(_compose(tmp_path, *overrides))


def test_python_m_memctrl_visualize(tmp_path):
    _make_run(tmp_path)
    args = [f"output_dir={tmp_path}", "++viz.gate=none", "++viz.subset=base", "++viz.episode=0"]
    proc = subprocess.run([sys.executable, "-m", "memctrl.visualize", "--config-name", "toy", *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "plots" / "filmstrip_none_base_0.png").is_file()
    assert (tmp_path / "plots" / "learning_curves.png").is_file()
