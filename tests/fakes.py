"""Minimal test doubles for the env and backbone contracts, for unit tests of the pipeline's own parts."""

from __future__ import annotations

import json

import torch


class CountingEnv:
    """An embodied env whose episode e lasts 3 + e % 3 steps; an action is valid iff it is in the skill list."""

    language_skill_set = ["turn left", "turn right", "navigate to the red ball", "pick up the red ball"]
    number_of_episodes = 5
    episode_language_instruction = "pick up the red ball"

    def __init__(self) -> None:
        self.contexts: list = []

    @staticmethod
    def action_target(action: str) -> str | None:
        """What the hindsight label rule reads: the object after "the" ("pick up the red ball" -> "red ball")."""
        return action.split(" the ", 1)[1] if " the " in action else None

    def reset(self, episode_index: int | None = None) -> dict:
        self.t = 0
        self.current_episode_index = episode_index or 0
        self.last_observation = {"description": "start", "objects": [], "env_step": 0}
        return self.last_observation

    def step(self, action, reasoning: str = "", context=None):
        self.contexts.append(context)
        self.t += 1
        valid = action in self.language_skill_set
        done = self.t >= 3 + self.current_episode_index % 3
        ball = {"name": "red ball", "type": "ball", "color": "red", "state": None, "direction": "ahead",
                "distance": 2, "room": (0, 0)}  # fmt: skip
        self.last_observation = {"description": f"step {self.t}", "objects": [ball], "env_step": self.t}
        info = {
            "task_success": float(done and valid), "task_progress": float(done), "last_action_success": float(valid),
            "env_feedback": "Last action executed successfully." if valid else "Last action is invalid.",
            "instruction": self.episode_language_instruction, "env_step": self.t, "action_id": 0,
            "action_description": action,
        }  # fmt: skip
        return self.last_observation, float(done and valid), done, info


class EchoBackbone:
    """Embeds an observation as its step number; acts with skill ``len(context) % n`` (so memory changes acts)."""

    embedding_dim = 8
    embeds_context = False
    embeds_action = False

    def __init__(self, invalid: bool = False) -> None:
        self.invalid = invalid
        self.calls = 0

    def embed(self, observation, instruction, context=(), action=None, *, action_names=None):
        return torch.full((self.embedding_dim,), float(observation["env_step"]))

    def act(self, observation, instruction, context, action_names):
        name = "fly away" if self.invalid else action_names[len(context) % len(action_names)]
        return json.dumps({"executable_plan": [{"action_id": 0, "action_name": name}]})

    def act_and_embed(self, observations, instructions, contexts, action_names):
        self.calls += 1
        responses = [
            self.act(*x) for x in zip(observations, instructions, contexts, action_names, strict=True)
        ]
        return responses, torch.stack(
            [self.embed(o, i) for o, i in zip(observations, instructions, strict=True)]
        )

    def should_keep(self, observation, instruction, context):
        return len(context) == 0

    def should_keep_batch(self, observations, instructions, contexts):
        return [
            self.should_keep(o, i, c) for o, i, c in zip(observations, instructions, contexts, strict=True)
        ]

    def reseed(self, seed):
        pass
