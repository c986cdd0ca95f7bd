"""What the guides say about the code is checked against the code (issue 10, item 8)."""

import dataclasses
import re
from pathlib import Path

import pytest

from node_rl.ppo import PPOConfig
from node_rl.ppo.__main__ import parser as ppo_parser

REPO = Path(__file__).resolve().parents[1]
PPO_GUIDE = (REPO / "docs" / "ppo.md").read_text()
ADAPTERS_GUIDE = (REPO / "docs" / "adapters.md").read_text()


def test_the_file_named_as_holding_the_ppo_loop_holds_it():
    named = re.search(r"loop reads top to bottom in\s+`([\w/]+\.py)`", PPO_GUIDE)
    assert named, "docs/ppo.md must say where the loop reads top to bottom"
    source = (REPO / named.group(1)).read_text()
    assert "def iteration(" in source and "def run(" in source
    # an iteration's steps, in this order, one call each: rollout, advantages, update, log; then the checkpoint
    steps = ("session.collect_rollout(", "buffer.advantages(", "ppo_update(", "session.finish_update(",
             "session.checkpoint()")
    places = [source.find(step) for step in steps]
    assert -1 not in places and places == sorted(places), dict(zip(steps, places))
    assert len(source.splitlines()) <= 90  # the whole loop fits on a screen or two, as CleanRL's does


def test_ppo_trains_a_reconstruction_term_only_where_the_guide_says_so():
    claims_ppo_uses_it = re.search(r"PPO can add it", ADAPTERS_GUIDE) is not None
    has_a_setting = any("recon" in field.name for field in dataclasses.fields(PPOConfig))
    assert claims_ppo_uses_it == has_a_setting


FLAG = r"(?<![\w-])--[a-z][a-z0-9-]*[a-z0-9]"
OUR_COMMANDS = re.compile(r"python -m node_rl\.(ppo|evaluate|compare)\b")
GENERATED_FORM_EXAMPLES = {"--some-field", "--flag", "--no-flag"}  # how docs/ppo.md explains the generated CLI


def _flags_in(text: str) -> set:
    """Flags on our three commands' lines, and in inline code spans (not in the bad-input table, whose
    wrong flags are the point)."""
    text = text.split("## Bad input")[0]
    flags = set()
    for line in text.splitlines():
        if OUR_COMMANDS.search(line):
            flags |= set(re.findall(FLAG, line))
        for span in re.findall(r"`([^`]+)`", line):
            flags |= set(re.findall(FLAG, span))
    return flags - GENERATED_FORM_EXAMPLES


# docs/scale-out.md starts Ray clusters and Slurm jobs: their commands' flags (and compare_bench's --rounds).
CLUSTER_FLAGS = {"--head", "--port", "--num-cpus", "--address", "--node-ip-address", "--block", "--generate",
                 "--job-name", "--nodes", "--ntasks-per-node", "--cpus-per-task", "--time", "--ntasks",
                 "--ip-address", "--rounds"}


@pytest.mark.parametrize("guide", ["README.md", "docs/ppo.md", "docs/rl.md", "docs/adapters.md", "docs/scale-out.md"])
def test_every_training_flag_a_guide_names_exists(guide):
    """A flag in a guide is one of the three commands' flags (or pip's/pytest's, listed here)."""
    from node_rl.compare.__main__ import parser as compare_parser
    from node_rl.bench.ppo import parser as ppo_bench_parser
    known = {option for action in ppo_parser()._actions for option in action.option_strings}
    known |= {option for action in compare_parser()._actions for option in action.option_strings}
    # python -m node_rl.evaluate
    known |= {"--episodes", "--deterministic", "--stochastic", "--video", "--seed", "--device"}
    known |= {option for action in ppo_bench_parser()._actions for option in action.option_strings}
    known |= {"--help", "--index-url", "--extra-index-url", "--upgrade", "--quiet", "--no-deps"}  # pip
    known |= {"--logdir"}  # tensorboard
    known |= {"--dist"}  # pytest-xdist's, in the README's test command
    known |= {"--strict"}  # mkdocs build's, in the README's documentation commands
    known |= CLUSTER_FLAGS if guide == "docs/scale-out.md" else set()
    unknown = _flags_in((REPO / guide).read_text()) - known
    assert not unknown, f"{guide} names flags no command has: {sorted(unknown)}"


RESULTS_GUIDE = REPO / "docs" / "results.md"
OUR_ROW = re.compile(r"^\| (Acrobot-v1|LunarLander-v3|HalfCheetah-v5|Ant-v5|Humanoid-v5|HumanoidStandup-v5"
                     r"|ppo|node-[\w:-]+) \|")  # our tables' rows; the paper's start with "PPO" or "NODE-PPO"


def test_every_figure_of_the_results_is_a_row_that_compare_wrote():
    """docs/results.md's table rows are copied from the table.md and aggregates.md files that
    docs/results/tabulate.sh writes from the committed runs, not typed: each must be one of their rows."""
    written = set()
    for path in (REPO / "docs" / "results").rglob("*.md"):
        written |= set(path.read_text().splitlines())
    rows = [line for line in RESULTS_GUIDE.read_text().splitlines() if OUR_ROW.match(line)]
    assert rows, "docs/results.md has no table rows of our runs"
    stale = [row for row in rows if row not in written]
    assert not stale, f"rows of docs/results.md that no tabulated file under docs/results/ holds: {stale}"


def test_every_plot_the_results_show_exists():
    plots = re.findall(r"!\[[^]]*\]\(([^)]+)\)", RESULTS_GUIDE.read_text())
    assert plots and all((RESULTS_GUIDE.parent / plot).is_file() for plot in plots), plots
