"""A custom gate: keep the first step of every episode and every k-th step after it.

A gate is any ``tensordict.nn.TensorDictModuleBase`` that reads ``MemoryControlEnv``'s observation (``embedding``,
``max_similarity``, ``agent_keep``, ``rule_keep``, ``first_step``, ``episode_index``, ...) and writes ``action``:
b, the keep bit, as a float ``(B, 1)``. ``memctrl.gates`` builds the paper's gates this way; this one is a
time-based rule a researcher might try as a cheap control between ``none`` and ``complete``.

It is played on the eval episodes of every BabyAI-EB subset (the ``toy`` config's count) with the planner
stand-in as the frozen agent, through ``memctrl.evaluation.evaluate_gate``, next to the ``none`` and ``complete``
gates, and summarised with ``memctrl.metrics.summarize``.

Run:
    python examples/custom_gate.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from memctrl.evaluation import evaluate_gate
from memctrl.factories import make_backbone
from memctrl.gates import make_gate
from memctrl.metrics import EpisodeRecord, summarize

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


class StrideGate(TensorDictModuleBase):
    """Keep step t of an episode iff ``t % stride == 0``: the first step, then every ``stride``-th one.

    The observation carries no step counter, only ``first_step``, so the gate counts steps itself, one row per
    sub-episode, restarting wherever ``first_step`` is set. It must therefore be called once per env step, as
    ``evaluate_gate`` and torchrl's collectors do.

    Args:
        stride: keep one step in ``stride``.

    Examples:
        >>> from tensordict import TensorDict
        >>> gate = StrideGate(2)
        >>> [gate(TensorDict(first_step=torch.tensor([[float(t == 0)]]), batch_size=[1]))["action"].item()
        ...  for t in range(4)]
        [1.0, 0.0, 1.0, 0.0]
    """

    def __init__(self, stride: int) -> None:
        super().__init__()
        if stride < 1:
            raise ValueError(f"stride must be a positive int, got {stride!r}")
        self.stride = stride
        self.in_keys = ["first_step"]
        self.out_keys = ["action"]
        self._step: torch.Tensor | None = None  # (B, 1): steps since each sub-episode started

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        first = tensordict.get("first_step") > 0.5  # (B, 1)
        if self._step is None or self._step.shape != first.shape:
            self._step = torch.zeros(first.shape, dtype=torch.long)
        else:
            self._step = self._step + 1
        self._step = torch.where(first, 0, self._step)
        tensordict.set("action", (self._step % self.stride == 0).float())
        return tensordict


def main(stride: int = 3, output_dir: str | Path | None = None) -> dict[str, dict]:
    """Evaluate ``StrideGate(stride)``, ``none`` and ``complete`` on the toy config's eval episodes.

    Returns ``{gate: {"success": average success, "kept_fraction": ..., "records": [EpisodeRecord, ...]}}``.
    """
    with tempfile.TemporaryDirectory() as tmp:
        with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
            cfg = compose(config_name="toy", overrides=[f"output_dir={output_dir or tmp}"])
        backbone = make_backbone(cfg.backbone)
        gates = {
            f"stride_{stride}": StrideGate(stride),
            "none": make_gate("none"),
            "complete": make_gate("complete"),
        }
        results = {}
        for name, gate in gates.items():
            records: list[EpisodeRecord] = evaluate_gate(
                cfg, gate, backbone, subsets=list(cfg.subsets), num_episodes=cfg.eval.episodes
            )
            summary = summarize(records, list(cfg.subsets))
            results[name] = {"success": summary["success"]["avg"], "kept_fraction": summary["kept_fraction"],
                             "records": records}  # fmt: skip
            print(f"{name:>9}: success {summary['success']['avg']:.2f}, kept fraction "
                  f"{summary['kept_fraction']:.2f} over {summary['episodes']} episodes")  # fmt: skip
    return results


if __name__ == "__main__":
    main()
