"""A custom embodied env: a corridor where the agent must remember the colour of a ball to pick the right door.

``MemoryControlEnv`` wraps any object with the embodied-env contract that ``BabyAIEBEnv`` and the EmbodiedBench
adapters share (EmbodiedBench's own, old-gym style):

- ``reset(episode_index=i)`` starts episode ``i`` and returns the observation, a dict with ``head_rgb`` (uint8
  ``(H, W, 3)``, what an MLLM looks at), ``description`` (text), ``env_step`` (the step count) and ``objects``
  (dicts with a ``name``: what ``memctrl.gates.keep_rule`` compares with the context; ``[]`` if the env has none);
- ``step(action, reasoning="", context=None)`` executes one action *name* (``""`` when nothing could be decoded:
  an invalid action) and returns ``(observation, reward, done, info)``; ``info`` holds ``task_success``,
  ``task_progress``, ``last_action_success`` and ``env_feedback``. ``context`` is the list of observation dicts
  the agent still holds in memory, for an env with a memory rule (BabyAI-EB's); this one ignores it;
- attributes ``language_skill_set`` (the action names of the current episode), ``episode_language_instruction``
  and ``number_of_episodes``.

(Expert collection, ``collectors.expert``, also reads ``last_observation``, and the hindsight label rule the
env's ``action_target(action)``; both are here too. An env may also name the actions whose effect no later view
shows with ``unseen_effect(action) -> bool``, which the ``rule`` gate and the hindsight rule keep; BabyAI-EB's are
passing a door and putting an object down. This env has none, so it leaves it out.)

``ColourCorridorEnv``: a ball of one of three colours lies at the start of a corridor of 2 to 5 cells; at its end
are three doors in a random order, and the task is the door of the ball's colour. ``CueAgent``, a rule agent
with the ``Backbone`` protocol, remembers the colour only through its memory context, so with no memory it can
only guess (about 1/3) and with complete memory it always succeeds.

Run:
    python examples/custom_env.py
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from memctrl.backbones.base import Backbone
from memctrl.envs.memory_env import MemoryControlEnv
from memctrl.evaluation import play_episodes
from memctrl.gates import make_gate
from memctrl.memory import MemoryEntry

COLOURS = {"red": (200, 30, 30), "green": (30, 170, 60), "blue": (40, 60, 210)}  # name -> RGB
WALL = (120, 120, 120)  # RGB of an empty corridor view
SUCCESS_FEEDBACK = "Last action executed successfully."


class ColourCorridorEnv:
    """The colour-cue corridor, one seeded list of ``number_of_episodes`` episodes.

    Keyword Args:
        number_of_episodes: episodes in the list; episode ``i`` is the same for the same ``seed``.
        seed: selects the episodes.
        resolution: side of ``head_rgb`` in pixels.

    Examples:
        >>> env = ColourCorridorEnv()
        >>> obs = env.reset(episode_index=0)
        >>> obs["head_rgb"].shape, obs["description"]
        ((32, 32, 3), 'You are at the start of a corridor. You see a blue ball on the floor. The corridor goes on ahead.')
        >>> env.step("go through the red door")[3]["env_feedback"]
        'Last action is invalid. There is no door here; the corridor goes on ahead.'
    """

    language_skill_set = ["move forward", *(f"go through the {c} door" for c in COLOURS)]
    episode_language_instruction = (
        "Go through the door that has the colour of the ball at the start of the corridor."
    )

    def __init__(self, *, number_of_episodes: int = 30, seed: int = 0, resolution: int = 32) -> None:
        self.number_of_episodes = number_of_episodes
        self.seed = seed
        self.resolution = resolution
        self.current_episode_index = -1
        self.last_observation: dict[str, Any] = {}

    @staticmethod
    def action_target(action: str) -> str | None:
        """The object an action names (``"go through the red door"`` -> ``"red door"``), for hindsight labels."""
        return action.removeprefix("go through the ") if action.startswith("go through the ") else None

    def reset(self, episode_index: int | None = None) -> dict[str, Any]:
        if episode_index is None:
            episode_index = (self.current_episode_index + 1) % self.number_of_episodes
        if not 0 <= episode_index < self.number_of_episodes:
            raise ValueError(f"episode_index={episode_index} is not in [0, {self.number_of_episodes})")
        rng = np.random.default_rng([self.seed, episode_index])
        self.current_episode_index = episode_index
        self.cue = str(rng.choice(list(COLOURS)))
        self.doors = [str(c) for c in rng.permutation(list(COLOURS))]  # left to right
        self.length = int(rng.integers(2, 6))  # "move forward" steps from the ball to the doors
        self.position, self.env_step, self.done = 0, 0, False
        self.last_observation = self._observe()
        return self.last_observation

    def step(
        self, action: str, reasoning: str = "", context: Sequence[dict[str, Any]] | None = None
    ) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        at_doors = self.position == self.length
        success, error = False, None
        if self.done:
            error = "The episode is over; call reset() to start the next one."
        else:
            self.env_step += 1
            if action == "move forward" and not at_doors:
                self.position += 1
            elif action == "move forward":
                error = "A wall of doors blocks the way; choose a door."
            elif action not in self.language_skill_set:
                error = f"{action!r} is not an action; choose one from language_skill_set."
            elif not at_doors:
                error = "There is no door here; the corridor goes on ahead."
            else:
                success, self.done = action == f"go through the {self.cue} door", True
            self.done = self.done or self.env_step >= self.length + 3  # a few invalid actions' slack
        self.last_observation = self._observe()
        info = {
            "task_success": float(success),
            "task_progress": float(success),
            "last_action_success": float(error is None),
            "env_feedback": SUCCESS_FEEDBACK if error is None else f"Last action is invalid. {error}",
            "instruction": self.episode_language_instruction,
            "env_step": self.env_step,
            "action_id": self.language_skill_set.index(action) if action in self.language_skill_set else -1,
            "action_description": action,
            "reasoning": reasoning,
        }
        return self.last_observation, float(success), self.done, info

    def _observe(self) -> dict[str, Any]:
        image = np.empty((self.resolution, self.resolution, 3), dtype=np.uint8)  # (H, W, 3)
        image[:] = WALL
        third, objects = self.resolution // 3, []
        if self.position == 0:
            image[third : 2 * third, third : 2 * third] = COLOURS[self.cue]  # the ball, in the middle
            objects.append({"name": f"{self.cue} ball", "type": "ball", "color": self.cue})
            text = f"You are at the start of a corridor. You see a {self.cue} ball on the floor."
        else:
            text = "You are in a corridor."
        if self.position == self.length:
            for k, colour in enumerate(self.doors):
                image[:, k * third : (k + 1) * third] = COLOURS[colour]
                objects.append({"name": f"{colour} door", "type": "door", "color": colour})
            sides = ", ".join(f"the {c} door {w}" for c, w in zip(self.doors, ("on your left", "ahead", "on your right"),
                                                                    strict=True))  # fmt: skip
            text += f" You see three doors: {sides}."
        else:
            text += " The corridor goes on ahead."
        return {"head_rgb": image, "description": text, "objects": objects, "env_step": self.env_step}


class CueAgent(Backbone):
    """A rule agent with the ``Backbone`` protocol: walk to the doors, take the one of the ball's colour.

    It knows the ball's colour only if the current view or a memory entry's description shows the ball; without
    it, it takes the leftmost door. The embedding is the view's mean colour in [0, 1] and two flags (a ball in
    view, doors in view): D = 5.
    """

    embedding_dim = 5
    embeds_context = False
    embeds_action = False

    def embed(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry] = (),
        action: str | None = None,
        *,
        action_names: Sequence[str] | None = None,
    ) -> torch.Tensor:
        colour = torch.as_tensor(observation["head_rgb"], dtype=torch.float32).mean(dim=(0, 1)) / 255  # (3,)
        text = observation["description"]
        return torch.cat([colour, torch.tensor([float(" ball " in text), float(" door" in text)])])  # (D,)

    def act(
        self,
        observation: dict[str, Any],
        instruction: str,
        context: Sequence[MemoryEntry],
        action_names: Sequence[str],
    ) -> str:
        doors = re.findall(r"the (\w+) door", observation["description"])
        seen = [observation["description"], *(entry.observation["description"] for entry in context)]
        balls = [match for text in seen for match in re.findall(r"a (\w+) ball", text)]
        if not doors:
            action = "move forward"
        else:
            action = f"go through the {balls[0] if balls else doors[0]} door"
        return json.dumps({"reasoning_and_reflection": f"I remember a {balls[0]} ball." if balls else "",
                           "executable_plan": [{"action_id": list(action_names).index(action),
                                                "action_name": action}]})  # fmt: skip

    def act_and_embed(
        self,
        observations: Sequence[dict[str, Any]],
        instructions: Sequence[str],
        contexts: Sequence[Sequence[MemoryEntry]],
        action_names: Sequence[Sequence[str]],
    ) -> tuple[list[str], torch.Tensor]:
        responses = [
            self.act(*args) for args in zip(observations, instructions, contexts, action_names, strict=True)
        ]
        embeddings = [self.embed(o, i) for o, i in zip(observations, instructions, strict=True)]
        return responses, torch.stack(embeddings)  # (B,), (B, D)

    def should_keep(
        self, observation: dict[str, Any], instruction: str, context: Sequence[MemoryEntry]
    ) -> bool:
        return " ball " in observation["description"]  # μ_Simple: the agent knows the ball matters

    def reseed(self, seed: int) -> None:
        pass  # deterministic


def main(num_episodes: int = 60, num_envs: int = 10, horizon: int | None = None) -> dict[str, float]:
    """Success rate of ``CueAgent`` on ``num_episodes`` corridors with the ``none`` and ``complete`` gates.

    ``horizon`` caps the entries handed to the agent: at ``horizon=2``, complete memory forgets the ball in the
    longer corridors, which is where choosing what to keep starts to matter.
    """
    out = {}
    for name in ("none", "complete"):
        envs = [ColourCorridorEnv(number_of_episodes=num_episodes) for _ in range(num_envs)]
        env = MemoryControlEnv(envs, CueAgent(), horizon=horizon, episodes="sequential")
        records = play_episodes(env, make_gate(name), "corridor", num_episodes)  # evaluate_gate's own loop
        out[name] = sum(r.success for r in records) / len(records)
        print(f"{name:>8} memory: success {out[name]:.2f} over {len(records)} corridors")
    return out


if __name__ == "__main__":
    main()
