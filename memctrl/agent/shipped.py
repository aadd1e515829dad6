"""The agent shipped with MemCtrl: a trained checkpoint in ``memctrl/agent/shipped/``, installed with the package.

``backbone.model: shipped`` (``configs/agent.yaml``) plays it; :func:`shipped_agent` is its directory, which
``AutoModelForImageTextToText`` / ``AutoProcessor`` load like any hub checkpoint. Beside the weights:

- ``pretrain.json``: what ``memctrl.agent.pretrain`` wrote (steps, seconds, losses, the val history, the
  ``HFBackbone`` options it was trained for);
- ``PROVENANCE.json``: the commit of the training code, the command and its resolved config, the seed, steps,
  wall time, the machine and its load while training, the learning curve and the val numbers (:data:`PROVENANCE_FIELDS`);
- ``trace.json``: the actions it takes on fixed val episodes, so a later change to the code that would make it
  play differently fails a test (``tests/test_shipped_agent.py``).

``python -m memctrl.agent.shipped --run D --commit C --command "..." [--val val.jsonl] [--load load.log]`` ships the
agent of a finished ``memctrl.pretrain_agent`` run ``D``; with ``--resume-state`` it writes the provenance of an
unfinished one beside its checkpoint instead, so a resume state kept between sessions says what it is.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
from pathlib import Path
from typing import Any

import torch

from memctrl.checkpoint import atomic_write_text, load_checkpoint
from memctrl.errors import ConfigError, MemCtrlError

SHIPPED_DIR = Path(__file__).resolve().parent / "shipped"
PROVENANCE, TRACE = "PROVENANCE.json", "trace.json"
LOAD_NOTE = "other work shared the second core"  # the provenance's default account of what else ran
PROVENANCE_FIELDS = ("commit", "command", "config", "seed", "steps", "wall_time_min", "machine", "load",
                     "learning_curve", "val", "versions", "parent")  # fmt: skip
TRACE_EPISODES = 1  # val episodes per subset in trace.json
TRACE_STEPS = 12  # steps per traced episode


def shipped_agent() -> Path:
    """The shipped agent's directory; a clear error if this copy of MemCtrl has none."""
    if not (SHIPPED_DIR / "model.safetensors").is_file():
        raise ConfigError(
            f"no shipped agent in {SHIPPED_DIR} (this copy of MemCtrl was installed without it): train one with "
            f"python -m memctrl.pretrain_agent pretrain=shipped output_dir=D and set backbone.model=D/agent"
        )
    return SHIPPED_DIR


def backbone_options(agent_dir: Path) -> dict[str, Any]:
    """The ``HFBackbone`` options an agent was trained for (its ``pretrain.json``)."""
    return json.loads((Path(agent_dir) / "pretrain.json").read_text())["backbone"]


def play_trace(agent_dir: Path, *, episodes: int = TRACE_EPISODES, steps: int = TRACE_STEPS) -> dict[str, list[str]]:
    """The actions the agent takes (decoded by name; ``""`` for an unreadable answer) on the first ``steps`` steps
    of val episodes ``0 .. episodes - 1`` of every subset, complete memory at h = 8, one thread."""
    from memctrl.backbones.hf import HFBackbone

    options = backbone_options(agent_dir)
    backbone = HFBackbone(str(agent_dir), **options)
    trace: dict[str, list[str]] = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the float sums, and so every greedy choice, as when it was recorded
    try:
        _play(backbone, options, episodes, steps, trace)
    finally:
        torch.set_num_threads(threads)
    return trace


def _play(backbone: Any, options: dict[str, Any], episodes: int, steps: int, trace: dict[str, list[str]]) -> None:
    from memctrl.envs.babyai import SUBSETS, BabyAIEBEnv
    from memctrl.envs.memory_env import first_action
    from memctrl.memory import MemoryBank, play_memory_step

    for subset in SUBSETS:
        env = BabyAIEBEnv(subset, split="val", resolution=options["image_size"])
        for index in range(episodes):
            observation, bank, actions = env.reset(index), MemoryBank(8), []
            names = list(env.language_skill_set)
            for _ in range(steps):
                texts, _ = backbone.act_and_embed([observation], [env.episode_language_instruction], [bank.context()],
                                                  [names])  # fmt: skip
                action = first_action(texts[0], names)  # unreadable: an invalid action, as MemoryControlEnv plays it
                actions.append(action)
                step = play_memory_step(env, bank, observation, action, True, reasoning=texts[0])
                observation = step.observation
                if step.done:
                    break
            trace[f"{subset}/{index}"] = actions


def ship(run_dir: Path, *, commit: str, command: str, val: list[dict] | None = None,
         load_log: Path | None = None, load_note: str = LOAD_NOTE, target: Path = SHIPPED_DIR,
         parent: Path | None = None) -> Path:  # fmt: skip
    """Copy the finished agent of the pretraining run ``run_dir`` to ``target`` with its provenance and trace.

    A warm restart's ``parent`` is the provenance of the agent it started from: ``parent``'s ``PROVENANCE.json``
    when given, else that of ``pretrain.init_from`` as the run saw it (a relative path resolved against the
    run's working directory, which Hydra records). A warm restart whose parent has no provenance there stops:
    ``memctrl/agent/shipped`` read from elsewhere may be another agent by now."""
    from memctrl.agent.pretrain import AGENT_DIR, WORK_DIR, is_finished

    run_dir = Path(run_dir)
    agent = run_dir / AGENT_DIR
    if not is_finished(agent):
        raise ConfigError(f"{agent} holds no finished agent (no pretrain.json): finish its pretraining first")
    summary = json.loads((agent / "pretrain.json").read_text())
    state = load_checkpoint(run_dir / WORK_DIR / "checkpoint.pt", "pretrain")
    # A warm restart (pretrain.init_from) keeps the provenance of the agent it started from: read it before the
    # target, which may be that agent, is replaced.
    config = _config(run_dir)
    parent_provenance = _parent_provenance(run_dir, config, parent)
    staging = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(agent, staging)
    provenance = _provenance(config, commit=commit, command=command, steps=summary["steps"],
                             seconds=summary["seconds"], threads=summary.get("torch_threads", 1),
                             losses=list(state["losses"]), val_history=summary.get("val_history", []),
                             load=_load(load_log, load_note), val=val or [], parent=parent_provenance)  # fmt: skip
    atomic_write_text(staging / PROVENANCE, json.dumps(provenance, indent=1))
    atomic_write_text(staging / TRACE, json.dumps(play_trace(staging), indent=1))
    shutil.rmtree(target, ignore_errors=True)
    os.replace(staging, target)
    return target


def _provenance(config: dict[str, Any], *, commit: str, command: str, steps: int, seconds: float, threads: int,
                losses: list[float], val_history: list, load: dict, val: list,
                parent: dict | None) -> dict[str, Any]:  # fmt: skip
    """The provenance record of a pretraining run with the resolved ``config`` (:data:`PROVENANCE_FIELDS`);
    ``parent``: :func:`_parent_provenance`."""
    every = max(1, len(losses) // 100)
    curve = [{"step": s + every, "answer_loss": round(sum(losses[s : s + every]) / every, 4)}
             for s in range(0, len(losses) - every + 1, every)]  # fmt: skip
    return {
        "commit": commit,
        "command": command,
        "config": config,
        "seed": config.get("seed", 0),
        "steps": steps,
        "wall_time_min": round(seconds / 60, 1),
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                    "torch_threads": threads, "platform": platform.platform()},  # fmt: skip
        "load": load,
        "learning_curve": {"answer_loss": curve, "val_success_complete_h8": val_history},
        "val": val,
        "versions": {name: _version(name) for name in ("torch", "transformers", "tokenizers", "memctrl")},
        # The agent this one was trained from (pretrain.init_from) and its whole provenance; None from scratch.
        "parent": parent,
    }


def _parent_provenance(run_dir: Path, config: dict[str, Any], parent: Path | None) -> dict[str, Any] | None:
    """``{"init_from": ..., **its PROVENANCE.json}`` of the agent the run started from (:func:`_parent_dir`);
    ``None`` from scratch."""
    init_from = (config.get("pretrain") or {}).get("init_from")
    where = _parent_dir(run_dir, init_from, parent)
    return None if where is None else {"init_from": init_from, **json.loads((where / PROVENANCE).read_text())}


def record_resume_state(run_dir: Path, *, commit: str, command: str, load_log: Path | None = None,
                        load_note: str = LOAD_NOTE, parent: Path | None = None) -> Path:  # fmt: skip
    """Write ``PROVENANCE.json`` beside the checkpoint of the *unfinished* pretraining run ``run_dir``, so a resume
    state kept between sessions says what it is: the same fields as a shipped agent's, read off the checkpoint
    (steps, minutes so far, the answer-loss curve, the in-run val) and the run's Hydra config, with
    ``status: unfinished`` and no val record. A finished run is shipped (:func:`ship`), not recorded here."""
    from memctrl.agent.pretrain import AGENT_DIR, WORK_DIR, is_finished

    run_dir = Path(run_dir)
    checkpoint = run_dir / WORK_DIR / "checkpoint.pt"
    if is_finished(run_dir / AGENT_DIR):
        raise ConfigError(f"{run_dir} is a finished run: ship it (python -m memctrl.agent.shipped --run {run_dir} "
                          f"--commit C --command ...) rather than recording a resume state")  # fmt: skip
    if not checkpoint.is_file():
        raise ConfigError(f"{checkpoint} does not exist: {run_dir} holds no resume state to record")
    state = load_checkpoint(checkpoint, "pretrain")
    config = _config(run_dir)
    provenance = {
        "status": "unfinished: a resume state, not a shipped agent; resume it with its command",
        **_provenance(config, commit=commit, command=command, steps=int(state["step"]),
                      seconds=float(state["elapsed"]), threads=(config.get("pretrain") or {}).get("torch_threads", 1),
                      losses=list(state["losses"]), val_history=json.loads(state["history"]),
                      load=_load(load_log, load_note), val=[], parent=_parent_provenance(run_dir, config, parent)),
    }  # fmt: skip
    out = checkpoint.with_name(PROVENANCE)
    atomic_write_text(out, json.dumps(provenance, indent=1))
    return out


def _parent_dir(run_dir: Path, init_from: str | None, parent: Path | None) -> Path | None:
    """The directory whose ``PROVENANCE.json`` is the run's parent (:func:`ship`); ``None`` from scratch."""
    if not init_from:
        if parent is not None:
            raise ConfigError(
                f"--parent {parent} was given, but the run {run_dir} started from scratch (no pretrain.init_from); "
                f"nothing was shipped. Leave --parent out for a run trained from scratch"
            )
        return None
    where = Path(parent) if parent is not None else Path(init_from)
    if parent is None and not where.is_absolute():
        where = _run_cwd(run_dir) / where
    if not (where / PROVENANCE).is_file():
        raise ConfigError(
            f"the run {run_dir} started from {init_from!r}, but {where} holds no {PROVENANCE}; nothing was shipped. "
            f"Pass --parent DIR, the directory of the agent it started from with its {PROVENANCE}"
        )
    return where


def _run_cwd(run_dir: Path) -> Path:
    """The working directory a Hydra run was started in (``.hydra/hydra.yaml``'s ``hydra.runtime.cwd``), else this one."""
    import yaml

    hydra = run_dir / ".hydra" / "hydra.yaml"
    if hydra.is_file():
        cwd = ((yaml.safe_load(hydra.read_text()) or {}).get("hydra") or {}).get("runtime", {}).get("cwd")
        if cwd:
            return Path(cwd)
    return Path.cwd()


def _config(run_dir: Path) -> dict[str, Any]:
    """The pretraining run's resolved config (Hydra's ``.hydra/config.yaml`` in the run's working directory, or
    ``config.yaml`` beside it), as a dict; empty when neither exists."""
    import yaml

    for path in (run_dir / ".hydra" / "config.yaml", run_dir / "config.yaml"):
        if path.is_file():
            return yaml.safe_load(path.read_text())
    return {}


def _load(load_log: Path | None, note: str) -> dict[str, Any]:
    """The 1-minute load average sampled while training (lines ``<time> <loadavg fields>``): min, mean, max, and
    ``note``: what else ran."""
    if load_log is None or not Path(load_log).is_file():
        return {}
    values = [float(line.split()[1]) for line in Path(load_log).read_text().splitlines() if line.strip()]
    return {"samples": len(values), "min": min(values), "mean": round(sum(values) / len(values), 2), "max": max(values),
            "note": f"1-minute load average of the whole machine ({os.cpu_count()} cores); {note}"}  # fmt: skip


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _version(name: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return None


def main() -> None:
    """``python -m memctrl.agent.shipped --run D --commit C --command "..."``: ship D's agent (``--resume-state``: record
    the provenance of D's unfinished state instead)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--run", required=True, type=Path, help="a finished memctrl.pretrain_agent output_dir "
                        "(an unfinished one with --resume-state)")
    parser.add_argument("--commit", required=True, help="the commit of the code that trained it")
    parser.add_argument("--command", required=True, help="the command that trained it")
    parser.add_argument("--val", type=Path, help="JSON lines of memctrl.agent.play on the val split")
    parser.add_argument("--load", type=Path, help="the load log sampled while it trained")
    parser.add_argument("--load-note", default=LOAD_NOTE, help="what else ran while it trained")
    parser.add_argument("--target", type=Path, default=SHIPPED_DIR)
    parser.add_argument("--parent", type=Path, help="the agent it started from, with its PROVENANCE.json "
                        "(default: the run's pretrain.init_from, resolved where the run was started)")
    parser.add_argument("--resume-state", action="store_true", help="D is unfinished: write its provenance beside "
                        "its checkpoint (D/pretrain/PROVENANCE.json) to keep it between sessions; ships nothing")
    args = parser.parse_args()
    torch.set_num_threads(1)
    val = [json.loads(line) for line in args.val.read_text().splitlines() if line.strip()] if args.val else None
    try:
        if args.resume_state:
            if val is not None:
                parser.error("--val is for a finished agent; a resume state carries only its in-run val")
            print(record_resume_state(args.run, commit=args.commit, command=args.command, load_log=args.load,
                                      load_note=args.load_note, parent=args.parent))  # fmt: skip
            return
        print(ship(args.run, commit=args.commit, command=args.command, val=val, load_log=args.load,
                   load_note=args.load_note, target=args.target, parent=args.parent))  # fmt: skip
    except MemCtrlError as err:
        parser.exit(2, f"error: {err}\n")


if __name__ == "__main__":
    main()
