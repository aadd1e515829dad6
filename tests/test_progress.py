"""One progress display per stage (memctrl/progress.py): the stage's name and its episodes done out of the whole
stage's total, a tqdm bar on a terminal and about ten plain lines elsewhere."""

from __future__ import annotations

import io
import re
from pathlib import Path

from hydra import compose, initialize_config_dir

from memctrl.progress import StageProgress
from memctrl.train import train

ROOT = Path(__file__).resolve().parents[1]


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_it_prints_a_plain_line_at_every_tenth_and_at_the_end():
    stream = io.StringIO()
    with StageProgress("expert", 40, stream=stream) as bar:
        for _ in range(40):
            bar.tick()
    lines = stream.getvalue().splitlines()
    assert [re.match(r"\[expert\] (\d+)/40 episodes \((\d+)%\), \d+m\d\ds$", line).groups() for line in lines] == [
        (str(4 * k), str(10 * k)) for k in range(1, 11)
    ]
    assert "\r" not in stream.getvalue()


def test_a_resumed_stage_starts_at_the_work_it_reuses_and_a_disabled_one_shows_nothing():
    stream = io.StringIO()
    bar = StageProgress("offline", 200, unit="steps", initial=120, stream=stream)
    bar.update(80)
    assert stream.getvalue().splitlines()[0] == "[offline] resumed at 120/200 steps"
    assert stream.getvalue().splitlines()[-1].startswith("[offline] 200/200 steps (100%)")
    quiet = io.StringIO()
    with StageProgress("eval", 10, enabled=False, stream=quiet) as bar:
        bar.update(10)
    assert quiet.getvalue() == ""


def test_on_a_terminal_it_is_one_tqdm_bar_named_by_the_stage():
    stream = Terminal()
    with StageProgress("online", 64, stream=stream) as bar:
        bar.update(32)
        bar.update(32)
    text = stream.getvalue()
    assert "online" in text and "64/64" in text and "\r" in text  # a bar redrawn in place
    assert "[online]" not in text  # not the plain lines


def test_a_toy_run_shows_one_display_per_stage_with_its_whole_total(tmp_path, capfd):
    """Every stage of the toy run reports its own total (expert: subsets x episodes; offline: heads x steps;
    online: batches x episodes; eval: methods x subsets x episodes), in about ten lines, ending at the total."""
    overrides = [f"output_dir={tmp_path}", "eval.methods=[none,complete,head_paper]", "eval.episodes=3",
                 "eval.horizons=[]", "expert.labels=[paper]", "online.init=head_paper", "logger.backend=",
                 "progress=true"]  # fmt: skip
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="toy", overrides=overrides)
    train(cfg)
    err = capfd.readouterr().err
    subsets = len(cfg.subsets)
    totals = {
        "expert": (subsets * cfg.expert.episodes_per_subset, "episodes"),
        "offline": (cfg.offline.steps, "steps"),
        "online": (cfg.online.iterations * cfg.online.episodes_per_batch, "episodes"),
        "eval": (3 * subsets * 3, "episodes"),
    }
    for stage, (total, unit) in totals.items():
        lines = [line for line in err.splitlines() if line.startswith(f"[{stage}] ")]
        assert 1 <= len(lines) <= 10, (stage, lines)
        assert lines[-1].startswith(f"[{stage}] {total}/{total} {unit} (100%)"), (stage, lines)
        shown = [int(line.split()[1].split("/")[0]) for line in lines]
        assert shown == sorted(shown)


def test_agent_pretraining_is_one_display_in_steps_or_in_its_clock_budget(tmp_path, capsys):
    """memctrl.agent.pretrain: under a step budget it counts steps, under a clock budget the budget's seconds (its
    step ceiling is not the total); each plain line carries the step and the loss."""
    from memctrl.agent import pretrain

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="pretrain_agent", overrides=["pretrain=toy", "pretrain.val_episodes=0"]).pretrain
    cfg.steps = 10
    pretrain(cfg, tmp_path / "steps", seed=0, progress=True)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("[pretrain agent] ")]
    assert 1 <= len(lines) <= 10 and lines[-1].startswith("[pretrain agent] 10/10 steps (100%)")
    assert re.search(r", step 10, loss \d+\.\d{3}$", lines[-1])
    cfg.steps, cfg.time_limit_min = 100000, 0.05  # 3 s of training
    pretrain(cfg, tmp_path / "clock", seed=0, progress=True)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("[pretrain agent] ")]
    assert lines and lines[-1].startswith("[pretrain agent] 3/3 s (100%)") and "/100000" not in "".join(lines)
