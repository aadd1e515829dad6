from __future__ import annotations

import json
import re

import pytest

from memctrl.compare import compare_runs, load_runs, main
from memctrl.metrics import pooled_paired_difference


def _method(outcomes: list[int], kept: float) -> dict:
    return {
        "success": {"avg": sum(outcomes) / len(outcomes)},
        "kept_fraction": kept,
        "outcomes": {"base": outcomes},
    }


def _run(tmp_path, name: str, seed: int, head: list[int], rival: list[int], **config) -> str:
    directory = tmp_path / name
    directory.mkdir()
    results = {
        "methods": {"complete": _method(rival, 1.0), "head_rl": _method(head, 0.25)},
        "config": {"seed": seed, "output_dir": str(directory), "backbone": {"p_distract": 0.06}, **config},
    }
    (directory / "results.json").write_text(json.dumps(results))
    return str(directory)


def test_pooled_difference_averages_each_episode_over_the_runs_first():
    # Per-episode differences averaged over the two runs: [1, 0.5, 0, -0.5] -> mean 0.25 over 4 episodes.
    pooled = pooled_paired_difference(
        [({"base": [1, 1, 0, 0]}, {"base": [0, 0, 0, 0]}), ({"base": [1, 0, 0, 0]}, {"base": [0, 0, 0, 1]})]
    )
    assert pooled["diff"] == pytest.approx(0.25) and pooled["episodes"] == 4
    sd = (sum((d - 0.25) ** 2 for d in (1, 0.5, 0, -0.5)) / 3) ** 0.5
    assert pooled["ci95"] == pytest.approx([0.25 - 1.959964 * sd / 2, 0.25 + 1.959964 * sd / 2])
    with pytest.raises(ValueError, match="different numbers of episodes"):
        pooled_paired_difference([({"base": [1]}, {"base": [0]}), ({"base": [1, 0]}, {"base": [0, 0]})])


def test_compare_pools_runs_that_differ_only_in_the_seed(tmp_path, capsys):
    a = _run(tmp_path, "seed0", 0, head=[1, 1, 0, 0], rival=[0, 0, 0, 0])
    b = _run(tmp_path, "seed1", 1, head=[1, 0, 0, 0], rival=[0, 0, 0, 1])
    comparison = compare_runs(load_runs([tmp_path / "seed0", tmp_path / "seed1"]))
    assert comparison["methods"]["head_rl"]["success"] == [0.5, 0.25]
    assert comparison["methods"]["head_rl"]["mean"] == pytest.approx(0.375)
    assert comparison["paired"]["head_rl"]["complete"]["diff"] == pytest.approx(0.25)
    assert set(comparison["paired"]["head_rl"]) == {"complete"}  # no none / novelty / random_rl in these runs

    out = tmp_path / "seeds.md"
    main([a, b, "--out", str(out)])
    printed = capsys.readouterr().out
    assert "| head_rl | 50.0 | 25.0 | 37.5 | 25.0 |" in printed
    assert "+25.0 [" in printed and out.read_text() == printed


def test_compare_refuses_runs_of_different_recipes(tmp_path):
    _run(tmp_path, "a", 0, head=[1, 0], rival=[0, 0])
    _run(tmp_path, "b", 1, head=[1, 0], rival=[0, 0], memory={"horizon": 4})
    with pytest.raises(ValueError, match="differs from .* in more than the seed: memory.horizon"):
        load_runs([tmp_path / "a", tmp_path / "b"])


def test_a_local_agent_is_compared_by_its_recorded_content_not_its_path(tmp_path):
    """Runs that recorded their agent's digest (results.json provenance) pool when the same checkpoint sat at two
    paths, and refuse to pool when the weights at one path changed between them."""

    def run(name: str, seed: int, model: str, agent: str) -> None:
        _run(tmp_path, name, seed, head=[1, 0], rival=[0, 0], backbone={"kind": "hf", "model": model})
        results = json.loads((tmp_path / name / "results.json").read_text())
        results["provenance"] = {"backbone_digest": agent}
        (tmp_path / name / "results.json").write_text(json.dumps(results))

    run("main", 0, "/work/main/agent", "aaa")
    run("copy", 1, "/work/copy/agent", "aaa")
    run("reshipped", 2, "/work/main/agent", "bbb")
    assert len(load_runs([tmp_path / "main", tmp_path / "copy"])) == 2
    with pytest.raises(ValueError, match=r"in more than the seed: backbone \(content\)"):
        load_runs([tmp_path / "main", tmp_path / "reshipped"])
    _run(tmp_path, "older", 3, head=[1, 0], rival=[0, 0], backbone={"kind": "hf", "model": "/work/main/agent"})
    with pytest.raises(ValueError, match=r"backbone \(content recorded by one run only\)"):
        load_runs([tmp_path / "main", tmp_path / "older"])  # a run from before the record: content unknown


def test_compare_names_a_missing_run_and_needs_two(tmp_path):
    _run(tmp_path, "a", 0, head=[1, 0], rival=[0, 0])
    with pytest.raises(FileNotFoundError, match="no results.json at .*missing"):
        load_runs([tmp_path / "a", tmp_path / "missing"])
    with pytest.raises(ValueError, match="at least 2 runs"):
        load_runs([tmp_path / "a"])


def test_a_run_with_an_unknown_method_stops_with_its_name_and_the_valid_ones(tmp_path):
    paths = []
    for seed in (0, 1):
        directory = tmp_path / f"old{seed}"
        directory.mkdir()
        results = {"methods": {"complete": _method([0, 1, 0, 1], 1.0), "head_offline": _method([1, 1, 0, 1], 0.9)},
                   "config": {"seed": seed, "output_dir": str(directory)}}  # fmt: skip
        (directory / "results.json").write_text(json.dumps(results))
        paths.append(directory)
    with pytest.raises(ValueError, match=r"old0/results.json has results for unknown methods \['head_offline'\]; "
                                         r"valid methods: \['none', 'complete'"):  # fmt: skip
        load_runs(paths)


def test_pair_compares_two_methods_and_against_two_recipes_pooled_per_episode(tmp_path, capsys):
    a = _run(tmp_path, "a0", 0, head=[1, 1, 0, 0], rival=[0, 0, 0, 0])
    b = _run(tmp_path, "a1", 1, head=[1, 0, 0, 0], rival=[0, 0, 0, 1])
    # Another recipe (a different lr) with the same seeds: its head wins one episode less in each run.
    c = _run(tmp_path, "b0", 0, head=[1, 0, 0, 0], rival=[0, 0, 0, 0], online={"lr": 0.1})
    d = _run(tmp_path, "b1", 1, head=[0, 0, 0, 0], rival=[0, 0, 0, 1], online={"lr": 0.1})
    main([a, b, "--pair", "head_rl:complete", "--against", c, d])
    printed = capsys.readouterr().out
    assert "| head_rl − complete | +25.0 [" in printed  # the paired table's head_rl - complete, pooled the same way
    assert "| head_rl | +25.0 [" in printed  # per episode over the runs: [0.5, 0.5, 0, 0], mean 0.25
    assert "| complete | +0.0 [+0.0, +0.0] |" in printed
    with pytest.raises(SystemExit):  # an unknown method is a usage error naming the valid ones
        main([a, b, "--pair", "head_rl:nothing"])
    assert "expected A:B with two methods" in capsys.readouterr().err
    # Runs that cannot be compared as asked: one line on stderr naming why, exit 2, no traceback.
    _refused(capsys, [a, b, "--against", d, c], "run 0 has seed 0 but its --against run seed 1")
    # Runs that played other episodes (another split) are refused, not compared episode by episode.
    v0 = _run(tmp_path, "v0", 0, head=[1, 0, 0, 0], rival=[0, 0, 0, 0], eval={"split": "val"})
    v1 = _run(tmp_path, "v1", 1, head=[0, 0, 0, 0], rival=[0, 0, 0, 1], eval={"split": "val"})
    _refused(capsys, [a, b, "--against", v0, v1], r"played different episodes \(eval.split: None vs 'val'\)")
    e = _run(tmp_path, "b2", 2, head=[0, 0, 0, 0], rival=[0, 0, 0, 1], online={"lr": 0.1})
    _refused(capsys, [a, b, "--against", c, d, e], "as many runs")


def _refused(capsys, argv: list[str], reason: str) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert re.fullmatch(rf"error: .*{reason}.*\n", err), err  # one line: no traceback


def test_the_command_names_a_missing_or_unreadable_run_in_one_line(tmp_path, capsys):
    a = _run(tmp_path, "a", 0, head=[1, 0], rival=[0, 0])
    _refused(capsys, [a, str(tmp_path / "missing")], "no results.json at .*missing: run `python -m memctrl.train")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "results.json").write_text('{"methods": {')  # a file cut short
    _refused(capsys, [a, str(broken)], "broken/results.json is not valid JSON")
    _refused(capsys, [a], "compare needs at least 2 runs, got 1")
