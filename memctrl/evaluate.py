"""``python -m memctrl.evaluate output_dir=D``: evaluate a run's methods again, beside it, training nothing.

It evaluates ``eval.methods`` with the heads saved under ``D/heads`` and writes ``D/evaluate/results.{json,md}``
(``D/evaluate_val/`` with ``eval.split=val``); the training run's own ``results.json`` is left as it is.
``'eval.methods=[none,head_rl]'``, ``memory.horizon=4`` or ``eval.episodes=20`` narrow or change what is measured;
an override of a setting only training reads (``offline.lr``, ``online.iterations``, ...) is refused, since the
heads keep the settings they were trained with (``state.json``; ``results.json`` records them). The library is
``memctrl.evaluation``.
"""

from __future__ import annotations

from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from memctrl.config import resolve_methods, resolve_subsets, validate_config
from memctrl.errors import run_cli
from memctrl.evaluation import CACHE_BLOCKS, evaluate_methods
from memctrl.rundir import RunDir, RunLock, RunState, StaleStageError, differences
from memctrl.stages import STAGES, resolve_own_agent, stage_config


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """The standalone evaluation: ``evaluate_methods`` into ``<output_dir>/evaluate[_<split>]``, holding the run
    directory's lock as ``train`` does (it writes the run's evaluation cache).

    It trains nothing, so it refuses an override of a setting that only training reads (``offline.lr``, ...): the
    heads it evaluates were trained with the values ``state.json`` records, and ``results.json`` records those. It
    checks the files of every finished stage first, as ``train`` does. Settings that change what is measured
    (``eval.*``, ``memory.horizon``, the backbone, the env, the reward, the seed) may differ."""
    validate_config(resolve_own_agent(cfg))
    resolve_subsets(resolve_methods(cfg))
    run = RunDir(cfg.output_dir)
    with RunLock(run.root):
        state = RunState(run.root)
        for name in state.stages:
            if name in STAGES and not STAGES[name].cached:
                state.verify(name)
                trained, here = _training_only(state.stages[name]["config"]), _training_only(stage_config(cfg, name))
                changes = differences(trained, here)
                if changes:
                    # The trained values, as overrides: a run trained with overrides is evaluated with the same ones.
                    same = " ".join(f"{k}={OmegaConf.to_yaml(v).strip() if isinstance(v, (list, dict)) else v}"
                                    for k, v in sorted(trained.items()) if here.get(k) != v)  # fmt: skip
                    raise StaleStageError(
                        f"memctrl.evaluate trains nothing, and the finished {name!r} stage in {run.root} trained with "
                        f"other settings than this command's (trained -> here: {changes}). Nothing was changed. To "
                        f"evaluate what was trained, give it the settings it trained with ({same}), or retrain with "
                        f"python -m memctrl.train restart_stage={name} and the new settings"
                    )
        return evaluate_methods(cfg, report_dir=run.report(cfg.eval.split))


def _training_only(config: dict[str, Any]) -> dict[str, Any]:
    """The flat keys of a stage's config that only training reads (not what evaluation measures under)."""
    return {key: value for key, value in config.items() if key.split(".")[0] not in CACHE_BLOCKS}


@hydra.main(config_path="pkg://configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_cli(evaluate, cfg)


if __name__ == "__main__":
    main()
