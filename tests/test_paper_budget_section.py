"""docs/results/paper_budget_section.py, the paper-budget grid's whole section, on a grid of 12 runs made up here whose
means, deltas and milestones are known in closed form, and on the committed SPS measurements."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from docs_scripts import load_script

from node_rl.compare.stats import using_resamples

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
EPISODE_STEPS = 1_000  # one episode finishes every 1,000 steps (the tasks' time limit)
BUDGET = 14_999_552
ENVS, MODELS, SEEDS = ("Humanoid-v5", "HalfCheetah-v5"), ("ppo", "node-rk4"), (1, 2, 3)
# every node-rk4 run's returns sit 5,000 above every ppo run's, so P(node-rk4 > ppo) is 1 with no spread
OFFSET = {"ppo": 0.0, "node-rk4": 5_000.0}
ELAPSED = {"ppo": (3_600.0, 7_200.0, 10_800.0), "node-rk4": (36_000.0, 36_000.0, 36_000.0)}
SPS_MEASUREMENTS = """# two measurements

## Run 1

| env | torso | default SPS | default steady | compile SPS | compile steady |
|---|---|---:|---:|---:|---:|
| Humanoid-v5 | mlp | 1,000 | 1,200 | 9 | 9 |
| Humanoid-v5 | node | 1,000 | 1,000 | 9 | 9 |
| HalfCheetah-v5 | mlp | 2,000 | 2,000 | 9 | 9 |
| HalfCheetah-v5 | node | 2,000 | 1,000 | 9 | 9 |

## Run 2

| env | torso | default SPS | default steady | compile SPS | compile steady |
|---|---|---:|---:|---:|---:|
| Humanoid-v5 | mlp | 600 | 600 | 9 | 9 |
| Humanoid-v5 | node | 600 | 400 | 9 | 9 |
| HalfCheetah-v5 | mlp | 1,000 | 1,500 | 9 | 9 |
| HalfCheetah-v5 | node | 1,000 | 1,000 | 9 | 9 |
"""


def _load(name: str):
    return load_script(RESULTS / f"{name}.py")


@pytest.fixture(scope="module")
def section_module():
    return _load("paper_budget_section")


def _seed_offset(model: str, seed: int) -> float:
    return OFFSET[model] + 1_000.0 * seed


def _mean_of_last_100_by(step: int, model: str, seed: int) -> float:
    """Episode k ends at step 1,000 k with return k + offset: the last 100 by a step are k_last - 99 ... k_last."""
    return step // EPISODE_STEPS - 49.5 + _seed_offset(model, seed)


def _run(grid: Path, env_id: str, model: str, seed: int, status: str = "finished") -> None:
    """A run whose k-th episode ends at step 1,000 k with return k + its offset and length 2 k, in two chunks."""
    folder = grid / env_id / model / f"seed-{seed}"
    (folder / "record").mkdir(parents=True)
    episodes = np.arange(1, BUDGET // EPISODE_STEPS + 1)
    for part in np.array_split(episodes, 2):
        lines = ["step,return,length"] + [f"{k * EPISODE_STEPS},{float(k + _seed_offset(model, seed))!r},{2 * k}"
                                          for k in part]
        (folder / "record" / f"episodes-{part[0] * EPISODE_STEPS}-{part[-1] * EPISODE_STEPS}.csv").write_text(
            "\n".join(lines) + "\n")
    final = _mean_of_last_100_by(BUDGET, model, seed)
    (folder / "summary.json").write_text(json.dumps({
        "status": status, "total_timesteps": BUDGET, "final_return": final,
        "final_ep_len": 2 * (final - _seed_offset(model, seed)), "elapsed_s": ELAPSED[model][seed - 1]}))


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    grid = tmp_path_factory.mktemp("grid")
    for env_id in ENVS:
        for model in MODELS:
            for seed in SEEDS:
                _run(grid, env_id, model, seed)
    sps = grid / "sps.md"
    sps.write_text(SPS_MEASUREMENTS)
    return grid


@pytest.fixture(scope="module")
def text(section_module, grid, tmp_path_factory):
    with using_resamples(2_000):
        return section_module.section(grid, tmp_path_factory.mktemp("out") / "paper-budget", sps_file=grid / "sps.md")


def _row(text: str, first_cells: str) -> list[str]:
    rows = [line for line in text.splitlines() if line.startswith(f"| {first_cells} |")]
    assert len(rows) == 1, (first_cells, rows)
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def _mean(text: str) -> float:
    return float(text.split(" ")[0].replace(",", ""))


@pytest.mark.parametrize("env_id", ENVS)
def test_final_returns_lengths_and_delta_norm_are_the_seeds_own(text, env_id):
    finals = {model: [_mean_of_last_100_by(BUDGET, model, s) for s in SEEDS] for model in MODELS}
    ppo = _row(text.split("\n\n")[1], f"{env_id} | ppo")
    node = _row(text.split("\n\n")[1], f"{env_id} | node-rk4")
    assert ppo[2] == node[2] == "3"
    assert _mean(ppo[3]) == pytest.approx(np.mean(finals["ppo"]), abs=0.005)
    assert node[4] == "; ".join(f"{s}: {value:,.1f}" for s, value in zip(SEEDS, finals["node-rk4"]))
    # ep_len is 2 k: twice the return less its offset, the same for every seed
    assert _mean(node[5]) == pytest.approx(2 * (BUDGET // EPISODE_STEPS - 49.5), abs=0.05)
    expected_norm = (np.mean(finals["node-rk4"]) - np.mean(finals["ppo"])) / abs(np.mean(finals["ppo"]))
    assert _mean(node[7]) == pytest.approx(expected_norm, abs=0.0005)
    low, high = map(float, re.search(r"\[(\S+), (\S+)\]", node[7]).groups())
    assert low <= expected_norm <= high
    per_seed = [(finals["node-rk4"][i] - finals["ppo"][i]) / finals["ppo"][i] for i in range(3)]
    assert node[8] == "; ".join(f"{s}: {value:+.3f}" for s, value in zip(SEEDS, per_seed))
    assert ppo[7] == ppo[8] == "—"
    paper = {"Humanoid-v5": ("3,468.8", "617.4", "+5.54"), "HalfCheetah-v5": ("5,812.5", "1,000.0", "+1.92")}
    assert tuple(node[9:12]) == paper[env_id]


def test_time_is_the_grids_and_delta_time_the_measurements_alone(text):
    table = text.split("\n\n")[2]
    ppo, node = _row(table, "Humanoid-v5 | ppo"), _row(table, "Humanoid-v5 | node-rk4")
    assert ppo[2].startswith("2.000 hr [")  # the mean of 1, 2 and 3 hours
    assert ppo[3] == "1: 1.000 hr; 2: 2.000 hr; 3: 3.000 hr"  # one unit in the table
    assert node[2] == "10.000 hr [10.000 hr, 10.000 hr]"
    # alone: 14,999,552 steps at 1,200 and 600 SPS (ppo), 1,000 and 400 (node-rk4); paired deltas 0.2 and 0.5
    assert _mean(ppo[4]) == pytest.approx(np.mean([BUDGET / 1_200, BUDGET / 600]) / 3600, abs=0.0005)
    assert _mean(node[4]) == pytest.approx(np.mean([BUDGET / 1_000, BUDGET / 400]) / 3600, abs=0.0005)
    assert node[5].startswith("+0.35 [") and node[6] == "+0.20; +0.50"
    assert ppo[5] == ppo[6] == "—"
    assert (node[7], node[8]) == ("13.440 hr", "+4.74")
    cheetah = _row(table, "HalfCheetah-v5 | node-rk4")
    assert cheetah[6] == "+1.00; +0.50" and cheetah[8] == "+10.61"


def test_rliable_iqm_and_the_probability_of_improvement(text):
    row = _row(text.split("\n\n")[4], "Humanoid-v5")
    # three runs: the IQM trims none and is their mean; every node-rk4 run beats every ppo run
    assert _mean(row[1]) == pytest.approx(np.mean([_mean_of_last_100_by(BUDGET, "ppo", s) for s in SEEDS]), abs=0.005)
    assert row[3] == "1.00 [1.00, 1.00]"


def test_milestones_give_each_seed_and_their_mean(text):
    table = text.split("\n\n")[5]
    milestones = (1_000_000, 3_000_000, 5_000_000, 10_000_000, BUDGET)
    for seed in SEEDS:
        assert _row(table, f"HalfCheetah-v5 | ppo seed {seed}")[2:] == [
            f"{_mean_of_last_100_by(m, 'ppo', seed):,.0f} / {2 * (m // EPISODE_STEPS - 49.5):,.0f}" for m in milestones]
    means = _row(table, "HalfCheetah-v5 | node-rk4")[2:]
    for milestone, cell in zip(milestones, means):
        expected = np.mean([_mean_of_last_100_by(milestone, "node-rk4", s) for s in SEEDS])
        assert _mean(cell) == pytest.approx(expected, abs=0.5)
        assert cell.endswith(f" / {2 * (milestone // EPISODE_STEPS - 49.5):,.0f}")


def test_each_task_gets_figure_4_and_its_episode_length_figure(text, section_module, grid, tmp_path):
    with using_resamples(100):
        section_module.section(grid, tmp_path, sps_file=grid / "sps.md")
    for env_id in ENVS:
        for name in (f"{env_id}-return.png", f"{env_id}-ep_len.png"):
            assert (tmp_path / name).read_bytes().startswith(b"\x89PNG")
            assert f"paper-budget/{name}" in text


def test_it_refuses_until_all_12_have_finished_and_partial_names_the_rest(section_module, grid, tmp_path):
    unfinished = tmp_path / "grid"
    for env_id in ENVS:
        for model in MODELS:
            for seed in SEEDS:
                if (env_id, seed) != ("HalfCheetah-v5", 3):
                    _run(unfinished, env_id, model, seed)
    _run(unfinished, "HalfCheetah-v5", "ppo", 3, status="interrupted")
    with pytest.raises(section_module.NotFinished, match=r"2 of 12 runs have not finished .*: HalfCheetah-v5 ppo "
                                                         r"seed 3, HalfCheetah-v5 node-rk4 seed 3; --partial"):
        section_module.section(unfinished, tmp_path / "out", sps_file=grid / "sps.md")
    assert not (tmp_path / "out").exists()
    with using_resamples(100):
        text = section_module.section(unfinished, tmp_path / "out", partial=True, sps_file=grid / "sps.md")
    assert text.startswith("**Partial: 10 of 12 runs have finished.** Not tabulated: HalfCheetah-v5 ppo seed 3, "
                           "HalfCheetah-v5 node-rk4 seed 3.")
    assert _row(text.split("\n\n")[1], "HalfCheetah-v5 | ppo")[2] == "2"


def test_a_finished_run_whose_record_stops_short_is_not_read_as_finished(section_module, grid, tmp_path):
    """The lanes write summary.json as they train, the record chunks only when `paper_budget.sh record` runs: a
    finished summary beside a record that ends 7.5M steps early must not give 15M figures from a 7.5M record."""
    short = tmp_path / "grid"
    for env_id in ENVS:
        for model in MODELS:
            for seed in SEEDS:
                _run(short, env_id, model, seed)
    record = short / "Humanoid-v5" / "ppo" / "seed-2" / "record"
    last_chunk = max(record.glob("*.csv"), key=lambda path: int(path.stem.split("-")[1]))
    last_chunk.unlink()
    with pytest.raises(section_module.NotFinished, match=r"1 of 12 runs .*: Humanoid-v5 ppo seed 2 \(finished, with "
                                                         r"a committed record to step 7,500,000 only: `bash "
                                                         r"docs/results/paper_budget.sh record` adds the rest\)"):
        section_module.section(short, tmp_path / "out", sps_file=grid / "sps.md")


def test_the_committed_measurements_agree_with_their_printed_delta_time(section_module):
    """The parser reads docs/results/paper_budget_sps.md's four default-mode measurements; where a measurement
    printed its own delta_time (from unrounded rates), the rates as printed give it within 0.01."""
    measurements = section_module.alone_rates()
    assert len(measurements) >= 4
    text = (RESULTS / "paper_budget_sps.md").read_text()
    printed = re.findall(r"^(\S+) default: delta_time ([+-][\d.]+)", text, re.MULTILINE)
    by_measurement = [printed[i:i + 2] for i in range(0, len(printed), 2)]  # Humanoid-v5's, then HalfCheetah-v5's
    assert by_measurement  # the last measurements printed theirs
    for measurement, lines in zip(measurements[-len(by_measurement):], by_measurement):
        for env_id, delta in lines:
            rates_as_printed = measurement[env_id, "mlp"] / measurement[env_id, "node"] - 1
            assert rates_as_printed == pytest.approx(float(delta), abs=0.011)


def test_measurements_that_are_missing_are_named_not_tabulated_as_blanks(section_module, tmp_path):
    sps = tmp_path / "sps.md"
    sps.write_text("# no measurement yet\n")
    with pytest.raises(section_module.NotFinished, match=r"sps.md holds no measurement of all four cells"):
        section_module.alone_rates(sps)


def test_the_update_diagnostics_are_tabulated_per_seed_where_the_record_holds_them(section_module, grid, tmp_path):
    assert "| Diagnostic |" not in section_module.section(grid, tmp_path / "without", partial=True,
                                                          sps_file=grid / "sps.md")  # no updates chunks yet
    folder = tmp_path / "grid"
    shutil.copytree(grid, folder)
    # Humanoid-v5 ppo seed 2: an update every 2,048 steps to the budget, approx_kl step / 1,000, entropy -1
    steps = range(2_048, BUDGET + 1, 2_048)
    lines = ["step,approx_kl,clipfrac,entropy"] + [f"{s},{s / 1e3!r},0.5,-1.0" for s in steps]
    (folder / "Humanoid-v5" / "ppo" / "seed-2" / "record" / f"updates-2048-{BUDGET}.csv").write_text(
        "\n".join(lines) + "\n")
    text = section_module.section(folder, tmp_path / "with", sps_file=folder / "sps.md")
    intervals = ((0, 1_000_000), (1_000_000, 3_000_000), (3_000_000, 5_000_000), (5_000_000, 10_000_000),
                 (10_000_000, BUDGET))
    expected = [f"{np.mean([s / 1e3 for s in steps if a < s <= b]):.3f}" for a, b in intervals]
    assert _row(text, "Humanoid-v5 | ppo | 2 | approx_kl")[4:] == expected
    assert _row(text, "Humanoid-v5 | ppo | 2 | entropy")[4:] == ["-1.0"] * 5
    assert _row(text, "HalfCheetah-v5 | node-rk4 | 3 | clipfrac")[4:] == ["not recorded"] * 5  # no chunk of its own


def _segment(from_step: int, cpu_capability: str, differs: tuple = ()) -> dict:
    """A provenance.json segment on a machine that differs from another only in torch's CPU capability;
    ``differs``: what the trainer wrote down on resuming, as it differs from the segment before."""
    machine = {"python": "3.11.7", "torch": "2.13.0+cpu", "torch_build": "cpu", "cpu_capability": cpu_capability,
               "cpu": "AMD EPYC", "device": "cpu", "mujoco": "4.2.0", "commit": "f31eca7" + "0" * 33}
    return {"from_step": from_step, "machine": machine, "differs": list(differs)}


def test_the_provenance_says_which_machine_trained_which_steps_of_each_run(section_module, grid, tmp_path):
    """The grid spans sessions on machines whose CPUs differ: compare's provenance lines name each machine and
    each run resumed on another, and a row per run says from which step each machine trained it."""
    folder = tmp_path / "grid"
    shutil.copytree(grid, folder)
    records = {("Humanoid-v5", "ppo", 1): [_segment(0, "AVX512"),
                                           _segment(626_688, "AVX2", ("CPU capability AVX512 -> AVX2",)),
                                           _segment(1_249_280, "AVX2")],  # a resume on the same machine
               ("HalfCheetah-v5", "ppo", 2): [_segment(0, "AVX2"), _segment(4_000_000, "AVX2")]}
    for (env_id, model, seed), segments in records.items():
        (folder / env_id / model / f"seed-{seed}" / "provenance.json").write_text(
            json.dumps({"format": 1, "segments": segments}))
    with using_resamples(100):
        text = section_module.section(folder, tmp_path / "out", sps_file=folder / "sps.md")
    provenance = text[text.index("Provenance:"):]
    assert "- Machine A (1 run; node-rl commit f31eca7): CPU AMD EPYC (AVX512)" in provenance
    assert "- Machine B (2 runs; node-rl commit f31eca7): CPU AMD EPYC (AVX2)" in provenance
    assert "- Not recorded: 10 of 12 runs" in provenance
    assert ("**Resumed elsewhere:** Humanoid-v5 ppo seed 1 ran on another machine or versions from step 626,688"
            in provenance) and provenance.count("Resumed elsewhere") == 1
    assert _row(provenance, "Humanoid-v5 | ppo | 1") == ["Humanoid-v5", "ppo", "1",
                                                         "A from step 0, B from step 626,688"]
    assert _row(provenance, "HalfCheetah-v5 | ppo | 2")[3] == "B from step 0"
    assert _row(provenance, "HalfCheetah-v5 | node-rk4 | 3")[3] == "not recorded"


def _finals(returns: dict) -> dict:
    """A results_table input: ``{(env, model): {seed: run}}`` of runs that hold only their summary's finals."""
    return {("Humanoid-v5", model): {seed: {"summary": {"final_return": value, "final_ep_len": 100.0}}
                                     for seed, value in zip(SEEDS, values)} for model, values in returns.items()}


def test_delta_norm_is_the_ratio_of_the_seeds_means_and_by_seed_pairs_seed_numbers(section_module):
    """The page says so: (mean node - mean ppo) / |mean ppo|, as compare's tables, not the mean of the three
    ratios beside it (here -0.400 against -0.289)."""
    with using_resamples(2_000):
        table = section_module.results_table(_finals({"ppo": (100.0, 200.0, 300.0), "node-rk4": (110.0, 120.0, 130.0)}))
    node = _row("\n".join(table), "Humanoid-v5 | node-rk4")
    assert node[7].startswith("-0.400 [")
    assert node[8] == "1: +0.100; 2: -0.400; 3: -0.567"
    # three seeds: the mean's percentile interval is their range, as the page's head says
    assert node[3] == "120.0 [110.0, 130.0]"


def test_a_diverged_run_is_named_with_its_reason_not_as_one_to_wait_for(section_module, grid, tmp_path):
    folder = tmp_path / "grid"
    shutil.copytree(grid, folder)
    summary_path = folder / "HalfCheetah-v5" / "node-rk4" / "seed-2" / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary_path.write_text(json.dumps({**summary, "status": "diverged", "reason": "a non-finite loss at update 9"}))
    named = (r"HalfCheetah-v5 node-rk4 seed 2 \(diverged: a non-finite loss at update 9; the grid does not train it "
             r"again until its folder is deleted\)")
    with pytest.raises(section_module.NotFinished, match=r"1 of 12 runs .*: " + named):
        section_module.section(folder, tmp_path / "out", sps_file=folder / "sps.md")
    with using_resamples(100):
        text = section_module.section(folder, tmp_path / "out", partial=True, sps_file=folder / "sps.md")
    assert re.match(r"\*\*Partial: 11 of 12 runs have finished\.\*\* Not tabulated: " + named + r"\. ", text)
    assert _row(text.split("\n\n")[1], "HalfCheetah-v5 | node-rk4")[2] == "2"


def test_the_bold_curve_is_the_seeds_mean_per_bin_over_the_steps_all_cover(section_module):
    """Seeds whose episodes end at other steps: one every 1,000 steps to 10,000 (value: the step), one every 2,500
    to 7,500 (value: twice the step). Per bin of 5,000 steps, each seed's mean first, then theirs."""
    first = (np.arange(1_000, 10_001, 1_000, dtype=float), np.arange(1_000, 10_001, 1_000, dtype=float))
    second = (np.array([2_500.0, 5_000.0, 7_500.0]), np.array([5_000.0, 10_000.0, 15_000.0]))
    centres, mean = section_module.binned_mean([first, second], 5_000)
    # the steps both cover end at 7,500: bins (0, 5,000] and (5,000, 10,000], the first seed's to 7,000 in the latter
    np.testing.assert_allclose(centres, [2_500.0, 7_500.0])
    np.testing.assert_allclose(mean, [(np.mean([1e3, 2e3, 3e3, 4e3, 5e3]) + np.mean([5e3, 1e4])) / 2,
                                      (np.mean([6e3, 7e3]) + 15e3) / 2])
