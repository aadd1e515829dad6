"""The paper's filmstrips (Figures 4-6): one eval episode replayed with a gate deciding b, a frame per step (the
observation the agent acted on), frames the gate discarded greyed out, the executed action and the env's feedback
under each, the instruction as the title and success in the corner.

How it departs from the paper: the filmstrip replays the episode on its own, so a stochastic backbone (the
planner's ``p_random_action``) may take other actions than in the batched evaluation behind ``results.json``.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memctrl.evaluation import control_keep_rate
from memctrl.factories import make_backbone, make_memory_env, make_method_gate
from memctrl.methods import METHODS
from memctrl.plots import DPI, pyplot

# Filmstrip layout (px): a title band, then rows of FRAMES_PER_ROW square tiles, each with a caption below.
TILE_PX = 160
CAPTION_PX = 64
GAP_PX = 8
MARGIN_PX = 12
TITLE_PX = 56
MIN_WIDTH_PX = 480  # so the title fits above a short episode
FRAMES_PER_ROW = 10
CAPTION_FONT = 6  # pt
CAPTION_CHARS = 34  # characters per caption line at CAPTION_FONT in TILE_PX
MAX_STEPS = 1000  # rollout bound, far above any episode (BabyAI-EB and EmbodiedBench stop at 30)


# -- filmstrip: play -------------------------------------------------------------------------------------------


@dataclass
class Frame:
    """One step of a filmstrip: the observation the agent acted on and what came of it.

    Attributes:
        rgb: ``head_rgb`` of the observation O_c, uint8 ``(H, W, 3)``.
        kept: the gate's b for this step (``(O_c, a)`` went into C).
        action: the action name the agent executed ("" when no valid action could be decoded).
        feedback: the env's ``env_feedback`` to that action.
    """

    rgb: np.ndarray
    kept: bool
    action: str
    feedback: str


@dataclass
class Episode:
    """A replayed episode: its frames, the instruction and whether the task succeeded."""

    gate: str
    subset: str
    index: int
    instruction: str
    success: bool
    frames: list[Frame]


class _RecordingEnv:
    """An embodied env that remembers, for every ``step``, the observation acted on, the action and ``info``.

    ``MemoryControlEnv`` keeps no record of discarded steps, so the filmstrip listens at the embodied env.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.steps: list[tuple[dict[str, Any], str, dict[str, Any]]] = []
        self._observation: dict[str, Any] = {}

    def __getattr__(self, name: str) -> Any:  # language_skill_set, number_of_episodes, ...
        return getattr(self.env, name)

    def reset(self, episode_index: int | None = None) -> dict[str, Any]:
        self.steps.clear()
        self._observation = self.env.reset(episode_index=episode_index)
        return self._observation

    def step(self, action: Any, reasoning: str = "", context: Any = None) -> tuple[dict, float, bool, dict]:
        observation, reward, done, info = self.env.step(action, reasoning=reasoning, context=context)
        self.steps.append((self._observation, action, info))
        self._observation = observation
        return observation, reward, done, info


def _gate_policy(cfg: DictConfig, gate: str, *, embedding_dim: int, results: dict[str, Any]) -> Any:
    """The policy for method ``gate`` as ``memctrl.evaluate`` runs it; a random control keeps at the rate
    ``control_keep_rate`` gives from its head's summary in ``results`` (``results.json``) when it is there, else
    at 0.5."""
    summaries = results.get("methods", {})
    keep_rate = control_keep_rate(gate, summaries) if METHODS[gate].copies in summaries else 0.5
    return make_method_gate(cfg, gate, embedding_dim=embedding_dim, keep_rate=keep_rate)


def play_episode(
    cfg: DictConfig, gate: str, subset: str, index: int, *, results: dict[str, Any] | None = None
) -> Episode:
    """Replay eval episode ``index`` of ``subset`` with ``gate`` deciding b (deterministically), rendered.

    Args:
        cfg: the run's config; the env renders ``head_rgb`` here whatever the agent reads.
        gate: one of ``memctrl.methods.METHODS``.
        subset: the eval subset (``eval_set``).
        index: the episode, ``0 <= index < number_of_episodes`` of the eval split.

    Keyword Args:
        results: the run's ``results.json`` (for the random gates' keep rates).
    """
    from memctrl.envs.babyai import SUBSETS

    if gate not in METHODS:  # before the backbone, which may be a 7B model
        raise ValueError(f"viz.gate={gate!r} is not a gate; choose one of {list(METHODS)} (or '' for none)")
    if subset not in SUBSETS:
        raise ValueError(f"viz.subset={subset!r} is not a subset; choose one of {list(SUBSETS)}")
    backbone = make_backbone(cfg.backbone)
    policy = _gate_policy(cfg, gate, embedding_dim=backbone.embedding_dim, results=results or {})
    env = make_memory_env(cfg, backbone=backbone, eval_set=subset, split="eval", episodes="sequential", num_envs=1,
                          ask_agent_keep=METHODS[gate].ask_agent_keep, render=True, wrap=_RecordingEnv)  # fmt: skip
    recorder, n = env.envs[0], env.envs[0].number_of_episodes
    if not 0 <= index < n:
        raise ValueError(f"viz.episode={index} is not an eval episode of {subset!r}: valid 0..{n - 1}")
    env.play_from(index)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(MAX_STEPS, policy=policy, break_when_any_done=True)  # (1, T)
    env.close()
    keeps = rollout["action"].reshape(-1) > 0.5  # (T,)
    if "head_rgb" not in recorder.steps[0][0]:
        raise ValueError(f"env.kind={cfg.env.kind!r} gave observations without head_rgb; cannot draw frames")
    frames = [
        Frame(np.asarray(obs["head_rgb"], dtype=np.uint8), bool(kept), action, info["env_feedback"])
        for (obs, action, info), kept in zip(recorder.steps, keeps.tolist(), strict=True)
    ]
    success = bool(rollout["next", "task_success"].reshape(-1)[-1] > 0.5)
    return Episode(gate, subset, index, recorder.episode_language_instruction, success, frames)


# -- filmstrip: draw -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilmstripLayout:
    """Pixel geometry of a filmstrip of ``num_frames`` tiles (origin top-left, as in the saved PNG)."""

    num_frames: int

    @property
    def columns(self) -> int:
        return min(self.num_frames, FRAMES_PER_ROW)

    @property
    def rows(self) -> int:
        return -(-self.num_frames // FRAMES_PER_ROW)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the PNG in pixels."""
        width = 2 * MARGIN_PX + self.columns * TILE_PX + (self.columns - 1) * GAP_PX
        height = TITLE_PX + self.rows * (TILE_PX + CAPTION_PX) + (self.rows - 1) * GAP_PX + MARGIN_PX
        return max(width, MIN_WIDTH_PX), height

    def tile_box(self, i: int) -> tuple[int, int, int, int]:
        """(left, top, right, bottom) pixels of frame ``i``'s image."""
        row, column = divmod(i, FRAMES_PER_ROW)
        left = MARGIN_PX + column * (TILE_PX + GAP_PX)
        top = TITLE_PX + row * (TILE_PX + CAPTION_PX + GAP_PX)
        return left, top, left + TILE_PX, top + TILE_PX


def grey_out(rgb: np.ndarray) -> np.ndarray:
    """A discarded frame as the paper draws it: grayscale (ITU-R 601 luma), halfway to white. uint8 (H, W, 3)."""
    luma = rgb[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)  # (H, W)
    light = (0.5 * luma + 127.5).round().astype(np.uint8)
    return np.repeat(light[..., None], 3, axis=-1)


def render_filmstrip(episode: Episode, path: Path, *, max_frames: int = 30) -> Path:
    """Draw ``episode`` as a filmstrip PNG of ``FilmstripLayout(min(len(frames), max_frames)).size`` pixels.

    Args:
        episode: the replayed episode (``play_episode``).
        path: the PNG to write.

    Keyword Args:
        max_frames: the most frames drawn; a longer episode is cut after them and the title says so.
    """
    if not episode.frames:
        raise ValueError(f"episode {episode.index} of {episode.subset!r} has no steps to draw")
    if max_frames < 1:
        raise ValueError(f"viz.max_frames must be a positive int, got {max_frames!r}")
    plt = pyplot()
    frames = episode.frames[:max_frames]
    layout = FilmstripLayout(len(frames))
    width, height = layout.size
    fig = plt.figure(figsize=(width / DPI, height / DPI), dpi=DPI)
    for t, frame in enumerate(frames):
        left, top, right, bottom = layout.tile_box(t)
        ax = fig.add_axes((left / width, 1 - bottom / height, TILE_PX / width, TILE_PX / height))
        ax.imshow(frame.rgb if frame.kept else grey_out(frame.rgb), aspect="auto")
        ax.set_axis_off()
        status = "kept" if frame.kept else "discarded"
        action = _wrap(frame.action or "(no valid action decoded)", 2)
        fig.text(left / width, 1 - (bottom + 2) / height, f"t={t} · {status}\n{action}\n{_wrap(frame.feedback, 3)}",
                 ha="left", va="top", fontsize=CAPTION_FONT, color="black" if frame.kept else "0.45",
                 linespacing=1.1)  # fmt: skip
    kept = sum(frame.kept for frame in episode.frames)
    cut = f", first {len(frames)} drawn" if len(frames) < len(episode.frames) else ""
    title = textwrap.wrap(episode.instruction, width * 2 // 15, max_lines=2, placeholder=" …")
    fig.text(
        MARGIN_PX / width, 1 - 6 / height, "\n".join(title), ha="left", va="top", fontsize=10, weight="bold"
    )
    fig.text(MARGIN_PX / width, 1 - (TITLE_PX - 4) / height,
             f"gate {episode.gate} · {episode.subset} · eval episode {episode.index} · "
             f"{len(episode.frames)} steps, {kept} kept{cut}",
             ha="left", va="bottom", fontsize=7, color="0.3")  # fmt: skip
    fig.text(1 - MARGIN_PX / width, 1 - 6 / height, "success" if episode.success else "failure", ha="right",
             va="top", fontsize=10, weight="bold", color="tab:green" if episode.success else "tab:red")  # fmt: skip
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _wrap(text: str, max_lines: int) -> str:
    return "\n".join(textwrap.wrap(text, CAPTION_CHARS, max_lines=max_lines, placeholder=" …"))
