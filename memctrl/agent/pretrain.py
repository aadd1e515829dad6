"""Train the agent from scratch by behaviour cloning on BabyAI-EB's train split; save it as a checkpoint.

``pretrain(cfg, output_dir)`` builds the tokenizer (``tokenizer.py``) and a tiny LLaVA (``model.py``), then runs
AdamW on the teacher's demonstrations (``teacher.py``) rendered exactly as ``HFBackbone`` prompts
(``data.py``), with a warm-up and a cosine decay. It prints validation success (BabyAI-EB's ``val`` split,
complete memory at h = 8, played through ``HFBackbone`` from a saved copy) every ``val_every`` steps and at the
end, and saves model and processor with ``save_pretrained`` into ``<output_dir>/agent/``, which then loads like
any hub checkpoint. An ``agent/`` that holds a finished agent (its ``pretrain.json``) is reused as it is.

Crash safety: the processor (vocabulary) is saved before the first step and the model, optimizer and step every
``checkpoint_every`` steps into ``<output_dir>/pretrain/``, atomically; a killed run resumes at the step of its
last checkpoint and, because batches are a fixed function of ``(seed, step)`` (``data.draw_chunk``), goes on with
the batches it would have seen. ``agent/`` appears in one rename, so it is never half written. The checkpoint and
the finished agent's summary record the settings (the ``pretrain:`` block and the seed): resuming or reusing with
other settings stops, naming each changed key, and changes nothing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from tqdm import tqdm
from transformers import AutoProcessor
from transformers.utils import logging as hf_logging

from memctrl.agent import data
from memctrl.agent.model import SUMMARY, build_agent, load_deeper, parameter_count
from memctrl.agent.teacher import BatchActor, backbone_actor
from memctrl.agent.tokenizer import build_tokenizer
from memctrl.checkpoint import atomic_write_text, load_checkpoint, save_checkpoint
from memctrl.errors import ConfigError
from memctrl.progress import StageProgress
from memctrl.rundir import differences, flatten

AGENT_DIR, WORK_DIR = "agent", "pretrain"
STAGE = "pretrain"
# Settings added after runs were recorded, each with the one value those runs had (rundir.differences' added).
ADDED_SETTINGS: dict[str, Any] = {"sighting": False, "memory_goal_repeat": 1}


def is_finished(agent_dir: Path) -> bool:
    """Whether ``agent_dir`` holds an agent a finished run saved (its summary is written last, inside it)."""
    return (agent_dir / SUMMARY).is_file() and (agent_dir / "config.json").is_file()


def agent_backbone_kwargs(cfg: Any) -> dict[str, Any]:
    """The ``HFBackbone`` options the agent is trained for: the prompt it learned and the image size it saw."""
    return {
        "prompt": cfg.prompt,
        "describe_observation": cfg.describe_observation,
        "image_size": cfg.image_size,
        "max_new_tokens": cfg.max_new_tokens,
    }


def pretrain(cfg: Any, output_dir: Path, *, seed: int, progress: bool = True) -> Path:
    """Train (or resume, or reuse) the agent; returns ``<output_dir>/agent``.

    Args:
        cfg: the ``pretrain:`` block (configs/pretrain/default.yaml documents every key).
        output_dir: the run's directory.

    Keyword Args:
        seed: seeds the vocabulary's corpus, the weights and the demonstrations.
        progress: show a tqdm bar.

    Examples:
        >>> agent = pretrain(cfg.pretrain, Path("outputs/agent"), seed=0)  # doctest: +SKIP
        >>> HFBackbone(str(agent), **agent_backbone_kwargs(cfg.pretrain))  # doctest: +SKIP
    """
    output_dir = Path(output_dir)
    agent_dir, work = output_dir / AGENT_DIR, output_dir / WORK_DIR
    settings = _settings(cfg, seed)
    if is_finished(agent_dir):
        summary = json.loads((agent_dir / SUMMARY).read_text())
        _check_settings(summary.get("settings"), settings, agent_dir, "reused")
        print(f"[pretrain] reusing the finished agent in {agent_dir}")
        return agent_dir
    if cfg.image_size != 7 * cfg.model.patch_size:
        raise ValueError(
            f"pretrain.image_size={cfg.image_size} must be 7 * model.patch_size = {7 * cfg.model.patch_size} px "
            f"(one patch per view tile)"
        )
    data.memory_policies(cfg)  # an unknown policy or a bad repeat stops here, before any work
    data.memory_goal_repeat(cfg)
    hf_logging.disable_progress_bar()
    torch.set_num_threads(cfg.torch_threads)
    processor_dir, checkpoint = work / "processor", work / "checkpoint.pt"
    start_from = Path(cfg.init_from) if cfg.get("init_from") else None
    if not (processor_dir / "tokenizer.json").is_file():
        if start_from is not None:  # the trained agent's own vocabulary
            processor = AutoProcessor.from_pretrained(start_from)
        else:
            tokenizer = build_tokenizer(data.corpus(cfg, seed))
            _, processor = build_agent(tokenizer, cfg.model, seed=seed)
        _save_dir(processor, processor_dir)
    processor = AutoProcessor.from_pretrained(processor_dir)
    model, _ = build_agent(processor.tokenizer, cfg.model, seed=seed)
    if start_from is not None and not checkpoint.is_file():
        # Another schedule on a trained agent (a warm restart): its weights, a fresh optimizer and schedule.
        from transformers import AutoModelForImageTextToText

        ratio = load_deeper(model, AutoModelForImageTextToText.from_pretrained(start_from).state_dict())
        grown = f", each decoder layer followed by {ratio - 1} identity layer(s)" if ratio > 1 else ""
        print(f"[pretrain] starting from the weights of {start_from}{grown}")
    model.config._attn_implementation = "sdpa"
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=cfg.lr, betas=(0.9, 0.95), weight_decay=cfg.weight_decay
    )
    step, losses, elapsed, history = 0, [], 0.0, []
    # What a resumed run must not forget about its earlier parts: where DAgger began, and where it resumed.
    # A checkpoint from before this record leaves DAgger unknown for its steps: "unrecorded_before" says so, and
    # is kept through later resumes.
    record: dict[str, Any] = {"dagger_from": None, "resumed_at": []}
    if checkpoint.is_file():
        state = load_checkpoint(checkpoint, STAGE)
        _check_settings(state.get("settings"), settings, checkpoint, "resumed")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, losses, elapsed = int(state["step"]), list(state["losses"]), float(state["elapsed"])
        history = json.loads(state["history"])
        record = json.loads(state["record"]) if "record" in state else {**record, "unrecorded_before": step}
        record["resumed_at"].append(step)
        print(f"[pretrain] resuming at step {step} of {cfg.steps} from {checkpoint}")
    print(
        f"[pretrain] agent: {parameter_count(model) / 1e6:.2f} M parameters, vocabulary {len(processor.tokenizer)}"
    )
    envs = data.train_envs(cfg.image_size)
    start, chunk_index, chunk = time.perf_counter() - elapsed, -1, []
    limit = 60 * cfg.time_limit_min if cfg.time_limit_min else math.inf  # s
    by_clock = math.isfinite(limit)
    # One display for the stage: under a clock budget it counts the budget's seconds (steps is only a ceiling).
    if by_clock:
        bar = StageProgress(
            "pretrain agent", max(1, int(limit)), unit="s", initial=int(elapsed), enabled=progress
        )
    else:
        bar = StageProgress("pretrain agent", cfg.steps, unit="steps", initial=step, enabled=progress)
    model.train()
    while step < cfg.steps and (time.perf_counter() - start) < limit:
        if step // cfg.steps_per_chunk != chunk_index:
            chunk_index = step // cfg.steps_per_chunk
            budget_used = max(step / cfg.steps, (time.perf_counter() - start) / limit)
            actor = None
            if cfg.dagger_share and budget_used >= cfg.dagger_start:
                actor = _actor(model, processor, cfg, work)
                if record["dagger_from"] is None:
                    record["dagger_from"] = step
            chunk = data.draw_chunk(cfg, envs, seed, chunk_index, actor)
            model.train()
        batch = data.encode(processor, chunk[step % cfg.steps_per_chunk], cfg)
        for group in optimizer.param_groups:
            group["lr"] = _learning_rate(cfg, step, (time.perf_counter() - start) / limit)
        loss, answer_loss = data.losses(model, processor, batch, cfg.prompt_loss_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        losses.append(answer_loss.item())
        note = f"step {step}, loss {sum(losses[-20:]) / len(losses[-20:]):.3f}"
        bar.update(int(time.perf_counter() - start) - bar.done if by_clock else 1, note=note)
        if cfg.val_every and step % cfg.val_every == 0 and step < cfg.steps:
            history.append(_validate(model, processor, cfg, work, step, seed))
            model.train()
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            _checkpoint(
                checkpoint, model, optimizer, step, losses, time.perf_counter() - start, history, settings, record
            )
    if by_clock and step < cfg.steps:  # the clock ended it: the budget is spent
        bar.update(bar.total - bar.done, note=f"step {step}")
    bar.close()
    seconds = time.perf_counter() - start
    _checkpoint(checkpoint, model, optimizer, step, losses, seconds, history, settings, record)
    final = _validate(model, processor, cfg, work, step, seed) if cfg.val_episodes else {}
    summary = {
        "steps": step,
        "planned_steps": cfg.steps,
        "seconds": round(seconds, 1),
        "parameters": parameter_count(model),
        "loss_first": _mean(losses[: cfg.report_window]),
        "loss_last": _mean(losses[-cfg.report_window :]),
        "val_success_complete_h8": final,
        "val_history": history,
        "reasoning": bool(getattr(cfg, "reasoning", False)),  # its answer states the teacher's goal first
        # The first step whose chunk the agent played, over every part of a resumed run (None: no DAgger).
        "dagger_from_step": record["dagger_from"],
        "resumed_at_steps": record["resumed_at"],
        "backbone": agent_backbone_kwargs(cfg),
        "init_from": str(start_from) if start_from is not None else None,
        "torch_threads": cfg.torch_threads,
        "settings": json.dumps(settings, sort_keys=True),  # what _check_settings compares on reuse
    }
    if "unrecorded_before" in record:  # dagger_from_step counts only the steps after it
        summary["dagger_unrecorded_before_step"] = record["unrecorded_before"]
    staging = output_dir / f".{AGENT_DIR}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    _save_dir(model, staging)
    processor.save_pretrained(staging)
    atomic_write_text(staging / SUMMARY, json.dumps(summary, indent=1))
    shutil.rmtree(agent_dir, ignore_errors=True)  # an unfinished leftover (no summary)
    os.replace(staging, agent_dir)
    print(f"[pretrain] saved the agent to {agent_dir} ({step} steps, {seconds / 60:.1f} min)")
    return agent_dir


def _learning_rate(cfg: Any, step: int, time_used: float) -> float:
    """Linear warm-up, then a cosine decay over whichever budget runs out first: the steps or the wall clock
    (``time_used`` is the fraction of ``time_limit_min`` spent), so a slow, shared CPU still ends decayed."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = max((step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps), time_used)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * min(1.0, progress)))


def _actor(model, processor, cfg: Any, work: Path) -> BatchActor:
    """The agent as it is now, as a DAgger actor on a batch of states: a saved copy played through ``HFBackbone``
    (greedy, one batched call a step)."""
    return backbone_actor(_snapshot(model, processor, cfg, work / "dagger_agent"))


def _validate(model, processor, cfg: Any, work: Path, step: int, seed: int) -> dict[str, Any]:
    """Val success with complete memory at h = 8, through ``HFBackbone`` loading a saved copy of the agent."""
    if not cfg.val_episodes:
        return {}
    # Imported here: ``python -m memctrl.agent.play`` imports this package (its __init__ imports this module), and
    # must not find play already imported.
    from memctrl.agent.play import success_rates

    backbone = _snapshot(model, processor, cfg, work / "val_agent")
    rates = success_rates(
        backbone, split="val", episodes=cfg.val_episodes, horizon=8, resolution=cfg.image_size, seed=seed
    )
    line = " ".join(f"{k}={v:.2f}" for k, v in rates.items())
    tqdm.write(f"[pretrain] step {step}: val success (complete, h=8, {cfg.val_episodes}/subset): {line}")
    return {"step": step, **{k: round(v, 3) for k, v in rates.items()}}


def _snapshot(model, processor, cfg: Any, directory: Path):
    """The agent as it is now, saved to ``directory`` and loaded back through ``HFBackbone`` like any checkpoint."""
    from memctrl.backbones.hf import HFBackbone

    _save_dir(model, directory)
    processor.save_pretrained(directory)
    return HFBackbone(str(directory), **agent_backbone_kwargs(cfg))


def _settings(cfg: Any, seed: int) -> dict[str, Any]:
    """The settings a run is made of, as flat dotted keys: the ``pretrain:`` block and the seed."""
    plain = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
    return {"seed": seed, **flatten(plain)}


def _check_settings(recorded: str | None, settings: dict[str, Any], where: Path, verb: str) -> None:
    """Stop when ``where`` was made with other settings than ``settings``; a file written before settings were
    recorded (2026-12-24) is resumed or reused with a printed note; one recorded before a key of
    :data:`ADDED_SETTINGS` existed had its value. A file written before ``dagger_batch``
    existed (2026-12-25) matches any value where neither run plays DAgger, as it changes nothing there; a DAgger
    run recorded without it drew its episodes one at a time on the chunk's random stream, which no setting repeats."""
    if recorded is None:
        print(
            f"[pretrain] {where} records no settings (written before they were recorded); {verb} with these"
        )
        return
    recorded = json.loads(recorded)
    if "dagger_batch" not in recorded and not recorded.get("dagger_share") and not settings.get("dagger_share"):
        recorded["dagger_batch"] = settings.get("dagger_batch")  # written before it existed; inert without DAgger
    changed = differences(recorded, settings, added=ADDED_SETTINGS)
    if changed:
        raise ConfigError(
            f"{where} was made with other settings than this run's ({changed}); nothing was changed. "
            f"Rerun with the recorded settings to resume or reuse it, or give another output_dir"
        )


def _checkpoint(
    path: Path, model, optimizer, step: int, losses: list[float], elapsed: float, history, settings, record
) -> None:
    state = {
        "step": step,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "losses": losses,
        "elapsed": elapsed,
        "history": json.dumps(history),
        "settings": json.dumps(settings, sort_keys=True),
        "record": json.dumps(record),
    }
    save_checkpoint(path, state)


def _save_dir(obj: Any, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    obj.save_pretrained(directory)


def _mean(values: list[float]) -> float:
    return round(sum(values) / len(values), 4) if values else float("nan")
