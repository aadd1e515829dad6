"""A frozen, deterministic encoder of an observation and an instruction: the CPU planner's "embedding".

It stands in for an MLLM's pooled hidden state so that μ can be trained on a CPU. Like the hidden state at the
end of an MLLM's response, which has read the observation, the instruction and the memory context and written
the proposed action, it describes (O_c, I, c, a): the memory entry μ decides on. Features (325 of them):

- the view: how close each visible (colour, type) object is (1 / (1 + distance)), which one is right ahead,
  door states, and a histogram of the 7×7 symbolic grid;
- what the agent carries;
- the instruction: the (colour, type) pairs, lone types and lone colours it mentions, plus a hashed word bag;
- the description: a hashed word bag;
- whether this is the episode's first observation;
- the context: which (colour, type) objects its observations show, which objects in view it does not show (new
  to memory), how full it is (entries / 8, capped at 1) and whether it holds the starting view;
- the proposed action a (a BabyAI-EB skill name, or none): its kind, and whether the object it names is one the
  instruction names, is in view, or is shown by the context.

The feature vector is zero-padded to ``embedding_dim`` and rotated by a fixed random orthogonal matrix (seeded),
so the embedding is dense like a real model's while losing nothing: an MLP can learn whatever the features hold.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from memctrl.envs.babyai.skills import SKILL_KINDS, parse_skill

COLORS = ("blue", "green", "grey", "purple", "red", "yellow")  # minigrid.core.constants.COLOR_NAMES
TYPES = ("ball", "box", "key", "door")
DOOR_STATES = ("open", "closed", "locked")
N_GRID_TYPES = 11  # minigrid.core.constants.OBJECT_TO_IDX
HASH_BUCKETS = 64
_PAIR = re.compile(r"\b(" + "|".join(COLORS) + r") (" + "|".join(TYPES) + r")s?\b")
_WORD = re.compile(r"[a-z]+")
N_CONTEXT_FEATURES = 24 + 24 + 1 + 1
N_ACTION_FEATURES = len(SKILL_KINDS) + 1 + 3
N_FEATURES = (
    24 + 24 + 18 + 24 + 24 + 4 + 6 + HASH_BUCKETS + HASH_BUCKETS + N_GRID_TYPES + 1 + N_CONTEXT_FEATURES
    + N_ACTION_FEATURES
)  # fmt: skip
FULL_CONTEXT = 8  # entries at which the fullness feature saturates


def _pair_index(color: str, kind: str) -> int:
    return COLORS.index(color) * len(TYPES) + TYPES.index(kind)


def _hash_bag(text: str) -> np.ndarray:
    bag = np.zeros(HASH_BUCKETS, dtype=np.float32)
    for word in _WORD.findall(text.lower()):
        bag[zlib.crc32(word.encode()) % HASH_BUCKETS] += 1.0  # crc32: stable across processes
    return bag / max(1.0, float(np.linalg.norm(bag)))


class ObservationEncoder:
    """``(observation, instruction, context, action) -> (D,)`` float tensor; frozen (no parameters), deterministic.

    Args:
        embedding_dim: D; at least ``N_FEATURES``.

    Keyword Args:
        seed: seed of the fixed orthogonal rotation.
    """

    def __init__(self, embedding_dim: int = 336, *, seed: int = 0) -> None:
        if embedding_dim < N_FEATURES:
            raise ValueError(
                f"embedding_dim must be >= {N_FEATURES} (the number of features), got {embedding_dim}"
            )
        self.embedding_dim = embedding_dim
        gaussian = np.random.default_rng(seed).standard_normal((embedding_dim, embedding_dim))
        q, _ = np.linalg.qr(gaussian)
        self._rotation = q.astype(np.float32)  # (D, D), orthogonal
        self._instruction_cache: dict[str, np.ndarray] = {}

    def features(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[Any] = (),
        action: str | None = None,
    ) -> np.ndarray:
        """The unrotated ``(N_FEATURES,)`` feature vector; ``context`` holds ``MemoryEntry`` s, oldest first, and
        ``action`` is the proposed skill name (``None``: no action)."""
        view = np.zeros(24, dtype=np.float32)
        ahead = np.zeros(24, dtype=np.float32)
        doors = np.zeros((len(COLORS), len(DOOR_STATES)), dtype=np.float32)
        for obj in observation.get("objects", ()):
            if obj["color"] in COLORS and obj["type"] in TYPES:
                view[_pair_index(obj["color"], obj["type"])] = 1.0 / (1.0 + obj.get("distance", 0))
                ahead[_pair_index(obj["color"], obj["type"])] = float(obj.get("direction") == "ahead")
                if obj["type"] == "door" and obj.get("state") in DOOR_STATES:
                    doors[COLORS.index(obj["color"]), DOOR_STATES.index(obj["state"])] = 1.0
        carrying = np.zeros(24, dtype=np.float32)
        if held := observation.get("carrying"):
            color, _, kind = held.partition(" ")
            if color in COLORS and kind in TYPES:
                carrying[_pair_index(color, kind)] = 1.0
        grid = np.zeros(N_GRID_TYPES, dtype=np.float32)
        if (symbolic := observation.get("symbolic")) is not None:
            grid = np.bincount(np.asarray(symbolic)[..., 0].ravel(), minlength=N_GRID_TYPES)[:N_GRID_TYPES]
            grid = grid.astype(np.float32) / max(1, np.asarray(symbolic)[..., 0].size)
        first = np.array([float(observation.get("env_step", 1) == 0)], dtype=np.float32)
        instruction_features = self._instruction_features(instruction)
        context_features = _context_features(view, context)
        return np.concatenate(
            [
                view,
                ahead,
                doors.ravel(),
                carrying,
                instruction_features,
                _hash_bag(observation.get("description", "")),
                grid,
                first,
                context_features,
                _action_features(action, view, context_features[:24], instruction_features[:24]),
            ]
        )

    def _instruction_features(self, instruction: str) -> np.ndarray:
        # (24 + 4 + 6 + 64,); instructions repeat for a whole episode, so cache them.
        if (cached := self._instruction_cache.get(instruction)) is not None:
            return cached
        text = instruction.lower()
        pairs = np.zeros(24, dtype=np.float32)
        for color, kind in _PAIR.findall(text):
            pairs[_pair_index(color, kind)] = 1.0
        words = set(_WORD.findall(text))
        kinds = np.array([float(k in words or k + "s" in words) for k in TYPES], dtype=np.float32)
        colors = np.array([float(c in words) for c in COLORS], dtype=np.float32)
        out = np.concatenate([pairs, kinds, colors, _hash_bag(text)])
        if len(self._instruction_cache) < 10_000:
            self._instruction_cache[instruction] = out
        return out

    def __call__(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[Any] = (),
        action: str | None = None,
    ) -> torch.Tensor:
        padded = np.zeros(self.embedding_dim, dtype=np.float32)
        padded[:N_FEATURES] = self.features(observation, instruction, context, action)
        return torch.from_numpy(self._rotation @ padded)  # (D,)


def _context_features(view: np.ndarray, context: Sequence[Any]) -> np.ndarray:
    """(50,): objects the context shows, objects in view it does not show, its fullness, the start view in it."""
    remembered = np.zeros(24, dtype=np.float32)
    start_kept = 0.0
    for entry in context:
        obs = entry.observation
        start_kept = max(start_kept, float(obs.get("env_step", 1) == 0))
        for obj in obs.get("objects", ()):
            if obj["color"] in COLORS and obj["type"] in TYPES:
                remembered[_pair_index(obj["color"], obj["type"])] = 1.0
    new = ((view > 0) & (remembered == 0)).astype(np.float32)
    fullness = min(1.0, len(context) / FULL_CONTEXT)
    return np.concatenate([remembered, new, np.array([fullness, start_kept], dtype=np.float32)])


def _action_features(
    action: str | None, view: np.ndarray, remembered: np.ndarray, named: np.ndarray
) -> np.ndarray:
    """(11,): the skill's kind (one-hot, last slot: none or unknown), and whether its object is named by the
    instruction, in view, or shown by the context."""
    kind, target = parse_skill(action)
    out = np.zeros(N_ACTION_FEATURES, dtype=np.float32)
    out[SKILL_KINDS.index(kind) if kind else len(SKILL_KINDS)] = 1.0
    color, _, kind_of = (target or "").partition(" ")
    if color in COLORS and kind_of in TYPES:
        pair = _pair_index(color, kind_of)
        out[-3:] = (named[pair], float(view[pair] > 0), remembered[pair])
    return out
