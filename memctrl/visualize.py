"""See what a MemCtrl run did: learning curves, the horizon sweep, and the paper's filmstrips (Figures 4-6).

Reads a finished (or partial) run under ``cfg.output_dir`` and writes PNGs under ``<output_dir>/plots``:

- ``learning_curves.png`` and ``sweep.png`` (``memctrl.plots``, which training also draws with);
- ``filmstrip_<gate>_<subset>_<episode>.png``: one eval episode replayed with ``viz.gate`` deciding b
  (``memctrl.filmstrip``).

The ``viz`` options (read with defaults, so the key may be absent): ``viz.gate`` (one of
``memctrl.factories.METHODS``, or "" for no filmstrip), ``viz.subset``, ``viz.episode`` (an eval-split index) and
``viz.max_frames`` (frames drawn; a longer episode is cut and the title says so).

Run:
    python -m memctrl.visualize output_dir=outputs/default
    python -m memctrl.visualize --config-name toy viz.gate=complete viz.subset=base viz.episode=3
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from memctrl.errors import run_cli
from memctrl.filmstrip import play_episode, render_filmstrip
from memctrl.plots import plot_run, read_results
from memctrl.rundir import RunDir


def visualize(cfg: DictConfig) -> dict[str, Path]:
    """Write the learning curves, the sweep plot (when the run has one) and the ``viz.gate`` filmstrip.

    Args:
        cfg: a composed config (``configs/default.yaml`` or a sibling); ``cfg.output_dir`` is the run to read.

    Returns:
        The written PNGs by name: ``learning_curves``, ``sweep`` (with a sweep), ``filmstrip`` (unless
        ``viz.gate`` is "").
    """
    run = RunDir(cfg.output_dir)
    written = plot_run(run)
    gate = cfg.viz.gate
    if gate:
        subset, index, max_frames = cfg.viz.subset, cfg.viz.episode, cfg.viz.max_frames
        episode = play_episode(cfg, gate, subset, index, results=read_results(run))
        path = run.plots / f"filmstrip_{gate}_{subset}_{index}.png"
        written["filmstrip"] = render_filmstrip(episode, path, max_frames=max_frames)
    return written


@hydra.main(config_path="pkg://configs", config_name="default", version_base="1.3")
def main(cfg: DictConfig) -> None:
    for name, path in run_cli(visualize, cfg).items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    main()
