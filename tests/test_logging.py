"""torchrl's loggers behind ``logger.backend``: CSV by default, off with "", a clear error for a missing extra."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from memctrl.factories import log_metrics, make_logger

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(config_name="toy", overrides=list(overrides))


def test_csv_backend_writes_prefixed_scalars(tmp_path):
    logger = make_logger(_cfg(), tmp_path / "logs")
    log_metrics(logger, {"train/offline_loss": 0.5, "rollout/keep_rate": 0.25}, step=3)
    scalars = tmp_path / "logs" / "memctrl" / "scalars"
    assert (scalars / "train" / "offline_loss.csv").read_text().strip() == "3,0.5"
    assert (scalars / "rollout" / "keep_rate.csv").read_text().strip() == "3,0.25"


def test_empty_backend_turns_logging_off(tmp_path):
    assert make_logger(_cfg("logger.backend="), tmp_path / "logs") is None
    log_metrics(None, {"train/x": 1.0}, step=0)  # a no-op, not an error
    assert not (tmp_path / "logs").exists()


def test_missing_optional_backend_names_the_extra(tmp_path, monkeypatch):
    for module in ("tensorboard", "torch.utils.tensorboard"):  # as on a machine without the extra
        monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(ImportError, match=r"pip install 'memctrl\[tensorboard\]'"):
        make_logger(_cfg("logger.backend=tensorboard"), tmp_path / "logs")
