"""Every row of docs/ppo.md's bad-input table, run as written: the doc cannot drift from the code.

Each row names a command (``RUN`` is a copy of one tiny finished run, ``OUT`` an empty folder, ``TINY`` the
tiny-batch flags), a setup applied to RUN first, a phrase of the one-line error (and, for ``compare --runs``,
of the warning before it) and the exit status. The command runs in-process through its CLI's ``main(argv)``.
Besides the row's message and status, every refusal (exit 2) is checked to change nothing: RUN is byte for
byte as the setup left it, and no path under OUT that the command names was created.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import pytest
import torch

from node_rl.compare.__main__ import main as compare_main
from node_rl.evaluate import main as evaluate_main
from node_rl.ppo.__main__ import main as ppo_main

import tiny_envs  # noqa: F401  (registers TinyNanReward-v0 and the other tiny ids the table uses)
from ppo_helpers import TINY, stderr_lines

DOC = Path(__file__).resolve().parents[1] / "docs" / "ppo.md"
SECTION = "## Bad input: every refusal, one line each"
HEADER = ["command", "setup", "message (one line on stderr)", "exit"]
MIN_ROWS = 25
MAINS = {"node_rl.ppo": ppo_main, "node_rl.evaluate": evaluate_main, "node_rl.compare": compare_main}


@dataclass
class Row:
    number: int
    command: str
    setup: str
    message: str
    exit: int
    warning: Optional[str] = None  # compare --runs: a phrase of the warning before the error

    @property
    def cli(self) -> str:
        return shlex.split(self.command)[2]

    @property
    def slug(self) -> str:
        """The words that tell this row from the others (for its test id): the command less its usual flags."""
        words, kept, index = shlex.split(self.command)[3:], [], 0
        usual = USUAL_PAIRS[self.cli]
        while index < len(words):
            complete = index + 2 >= len(words) or words[index + 2].startswith("--") or words[index + 2] in USUAL_WORDS
            if words[index] in USUAL_WORDS:
                index += 1
            elif complete and " ".join(words[index:index + 2]) in usual:
                index += 2
            else:
                kept.append(re.sub(r"^-(?=[0-9])", "minus-", words[index]))
                index += 1
        text = "-".join([self.cli.split(".")[1], *kept, *([] if self.setup == "—" else [self.setup])])
        return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:80]


USUAL_WORDS = {"TINY", "--no-progress"}
_TINY_PAIRS = {"--num-steps 16", "--num-minibatches 2", "--update-epochs 1"}
USUAL_PAIRS = {  # flags most rows of a command share
    "node_rl.ppo": {"--env-id CartPole-v1", "--policy mlp", "--total-timesteps 64", "--total-timesteps 96",
                    "--run-dir OUT/run", *_TINY_PAIRS},
    "node_rl.evaluate": {"--episodes 1"},
    "node_rl.compare": {"--env-id CartPole-v1", "--models ppo", "--seeds 1", "--total-timesteps 1024",
                        "--out OUT/grid", "--out OUT/table"},
}


def _code(cell: str, what: str, number: int) -> str:
    """The text of a cell that is one code span (`x`, or ``x`` when x holds a backtick)."""
    match = re.fullmatch(r"(`+) ?(.*?) ?\1", cell)
    if not match:
        raise ValueError(f"row {number}: the {what} cell must be one code span in backticks, got {cell!r}")
    return match.group(2)


def _cells(line: str) -> list[str]:
    if not (line.startswith("|") and line.endswith("|")):
        raise ValueError(f"not a table line: {line!r}")
    return [cell.strip() for cell in line[1:-1].split("|")]


def read_table(doc: Optional[Path] = None) -> list[Row]:
    """The rows of the section's table; ValueError for a missing section, a malformed row or too few rows."""
    doc = DOC if doc is None else doc
    text = doc.read_text()
    if SECTION not in text:
        raise ValueError(f"{doc} has no section {SECTION!r}")
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    lines = [line.strip() for line in section.splitlines() if line.strip().startswith("|")]
    if len(lines) < 2 or _cells(lines[0]) != HEADER or not all(re.fullmatch(r":?-+:?", c) for c in _cells(lines[1])):
        raise ValueError(f"the table must start with the header | {' | '.join(HEADER)} | and a separator line")
    rows = []
    for number, line in enumerate(lines[2:], start=1):
        cells = _cells(line)
        if len(cells) != len(HEADER):
            raise ValueError(f"row {number} has {len(cells)} cells, not {len(HEADER)}: {line!r}")
        command, setup, message, status = cells
        command = _code(command, "command", number)
        if not re.fullmatch(r"python -m node_rl\.(ppo|evaluate|compare)( .*)?", command):
            raise ValueError(f"row {number}: the command must be python -m node_rl.ppo|evaluate|compare ...: "
                             f"{command!r}")
        if setup != "—":
            setup = _code(setup, "setup", number)
        if not re.fullmatch(r"[0-9]+", status):
            raise ValueError(f"row {number}: the exit cell must be a number, got {status!r}")
        warning = None
        if " after the warning " in message:
            message, warning = (part.strip() for part in message.split(" after the warning ", 1))
            warning = _code(warning, "warning", number)
        rows.append(Row(number, command, setup, _code(message, "message", number), int(status), warning))
    if len(rows) < MIN_ROWS:
        raise ValueError(f"the bad-input table has {len(rows)} rows, fewer than {MIN_ROWS}")
    return rows


# -- setups: what is done to RUN (or OUT) before the command ---------------------------------------

class RunsCode:
    """Unpickling this calls ``open(marker, 'w')``: what a malicious checkpoint would do, harmlessly."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _write_config(run: Path, **changes) -> None:
    config = json.loads((run / "config.json").read_text())
    for key, value in changes.items():
        if value is None:
            del config[key]
        else:
            config[key] = value
    (run / "config.json").write_text(json.dumps(config))


def _crafted_checkpoint(run: Path, out: Path) -> Callable[[], None]:
    marker = out.parent / "code-ran"
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["payload"] = RunsCode(marker)
    torch.save(state, run / "checkpoint.pt")
    torch.load(run / "checkpoint.pt", weights_only=False)  # a real attack: a plain unpickler runs it
    assert marker.exists()
    marker.unlink()

    def no_code_ran():
        assert not marker.exists(), "loading the crafted checkpoint ran its code"
    return no_code_ran


def _truncate(path: Path, size: int) -> None:
    path.write_bytes(path.read_bytes()[:size])


def _holds(name: str, content: bytes):
    """The setup that replaces RUN/name's bytes."""
    def setup(run: Path, out: Path) -> None:
        (run / name).write_bytes(content)
    return setup


def _with_status(run: Path, out: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "status": "interrupted"}))


def _taken_is_a_file(run: Path, out: Path) -> None:
    (out / "taken").write_text("a file, not a folder")


VICTIM_TEXT = "a file of the user's\n"


def _linked_to_a_victim(name: str):
    """The setup that makes RUN/name a symbolic link to a file of the user's, OUT/victim.txt; its check after
    the command is that the file is as it was."""
    def setup(run: Path, out: Path):
        victim = out / "victim.txt"
        victim.write_text(VICTIM_TEXT)
        (run / name).unlink(missing_ok=True)
        (run / name).symlink_to(victim)

        def victim_untouched():
            assert victim.read_text() == VICTIM_TEXT, f"the command wrote through RUN/{name}"
        return victim_untouched
    return setup


def _fifo_at(name: str):
    def setup(run: Path, out: Path) -> None:
        (run / name).unlink()
        os.mkfifo(run / name)
    return setup


def _rewritten_checkpoint(change: Callable[[dict], None]):
    """The setup that loads RUN's checkpoint, changes its state in place, and saves it back."""
    def setup(run: Path, out: Path) -> None:
        state = torch.load(run / "checkpoint.pt", weights_only=True)
        change(state)
        torch.save(state, run / "checkpoint.pt")
    return setup


def _two_column_chunk(run: Path, out: Path) -> None:
    (run / "record").mkdir()
    (run / "record" / "episodes-0-64.csv").write_text("step,return\n24,12.0\n")


def _fifo_event_file(run: Path, out: Path) -> None:
    os.mkfifo(run / "events.out.tfevents.0.fifo")


def _first_weight(state: dict) -> torch.Tensor:
    return state["model"][next(iter(state["model"]))]


# name in the table's setup cell -> function(RUN, OUT) returning None or a check to run after the command
SETUPS: dict[str, Callable[[Path, Path], Optional[Callable[[], None]]]] = {
    "—": lambda run, out: None,
    "checkpoint.pt holds text bytes": _holds("checkpoint.pt", b"not a checkpoint"),
    "checkpoint.pt truncated to 1000 bytes": lambda run, out: _truncate(run / "checkpoint.pt", 1000),
    "checkpoint.pt is a crafted pickle that runs code": _crafted_checkpoint,
    "checkpoint.pt removed": lambda run, out: (run / "checkpoint.pt").unlink(),
    "config.json holds invalid JSON": _holds("config.json", b'{"env_id": '),
    "config.json holds [1, 2]": _holds("config.json", b"[1, 2]"),
    "config.json lacks env_id": lambda run, out: _write_config(run, env_id=None),
    'config.json has learning_rate "abc"': lambda run, out: _write_config(run, learning_rate="abc"),
    "config.json has hidden 128 (trained with 64)": lambda run, out: _write_config(run, hidden=128),
    "summary.json holds invalid JSON": _holds("summary.json", b'{"status": "finished",'),
    "summary.json holds binary bytes": _holds("summary.json", b"\x80\x04\x95\x1a\xff"),
    "summary.json holds [1, 2]": _holds("summary.json", b"[1, 2]"),
    'summary.json has status "interrupted"': _with_status,
    "OUT/taken is a file": _taken_is_a_file,
    ".lock is a link to OUT/victim.txt": _linked_to_a_victim(".lock"),
    "checkpoint.pt is a link to OUT/victim.txt": _linked_to_a_victim("checkpoint.pt"),
    "config.json is a FIFO": _fifo_at("config.json"),
    "summary.json is a FIFO": _fifo_at("summary.json"),
    "config.json nested 100,000 deep": _holds("config.json", b"[" * 100_000 + b"]" * 100_000),
    "summary.json nested 100,000 deep": _holds("summary.json", b"[" * 100_000 + b"]" * 100_000),
    "checkpoint.pt's model has a tensor of another shape": _rewritten_checkpoint(
        lambda state: state["model"].update({next(iter(state["model"])): torch.zeros(3, 3, 3)})),
    "checkpoint.pt has obs_normalizer 'x'": _rewritten_checkpoint(lambda state: state.update(obs_normalizer="x")),
    "checkpoint.pt has global_step -5": _rewritten_checkpoint(lambda state: state.update(global_step=-5)),
    "checkpoint.pt has global_step 50 (2 updates of 32)": _rewritten_checkpoint(
        lambda state: state.update(global_step=50)),
    "checkpoint.pt has a nan model weight": _rewritten_checkpoint(
        lambda state: _first_weight(state).view(-1)[0].fill_(math.nan)),
    'config.json has hidden "sixty-four" and total_timesteps "64"':
        lambda run, out: _write_config(run, hidden="sixty-four", total_timesteps="64"),
    "record/episodes-0-64.csv has 2 columns": _two_column_chunk,
    "an event file is a FIFO": _fifo_event_file,
    "checkpoint.pt has an rng state of 10 bytes": _rewritten_checkpoint(
        lambda state: state["rng"].update(torch=torch.zeros(10, dtype=torch.uint8))),
}


# -- running a row ------------------------------------------------------------------------------

def argv_of(row: Row, run: Path, out: Path) -> list[str]:
    argv = []
    for word in shlex.split(row.command)[3:]:
        if word == "TINY":
            argv += TINY
        elif word == "RUN" or word.startswith("RUN/"):
            argv.append(str(run) + word[3:])
        elif word == "OUT" or word.startswith("OUT/"):
            argv.append(str(out) + word[3:])
        else:
            argv.append(word)
    return argv


def with_paths(text: str, run: Path, out: Path) -> str:
    """A message cell's text with the placeholders RUN and OUT replaced by the folders' paths."""
    return re.sub(r"\b(RUN|OUT)\b", lambda m: str(run if m.group(1) == "RUN" else out), text)


def named_out_paths(argv: list[str], out: Path) -> list[Path]:
    return [Path(word) for word in argv if word.startswith(str(out) + "/")]


def snapshot(folder: Path) -> dict[str, object]:
    """Every entry under ``folder`` as it is, the lock included, without following a link or opening a FIFO."""
    entries = {}
    for path in sorted(folder.rglob("*")):
        mode = os.lstat(path).st_mode
        if stat.S_ISLNK(mode):
            entries[str(path.relative_to(folder))] = ("link", os.readlink(path))
        elif stat.S_ISREG(mode):
            entries[str(path.relative_to(folder))] = path.read_bytes()
        elif not stat.S_ISDIR(mode):
            entries[str(path.relative_to(folder))] = ("special", stat.S_IFMT(mode))
    return entries


def run_main(cli: str, argv: list[str]) -> int:
    try:
        return MAINS[cli](argv)
    except SystemExit as stop:
        return stop.code


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """One tiny finished run for the whole module; each row works on a copy of it."""
    run_dir = tmp_path_factory.mktemp("table") / "run"
    argv = ["--env-id", "CartPole-v1", "--policy", "mlp", *TINY, "--total-timesteps", "64", "--run-dir", str(run_dir)]
    assert run_main("node_rl.ppo", argv) == 0
    return run_dir


def _table_params():
    try:
        rows = read_table()
    except ValueError as error:  # collected as one failing test, naming what is wrong with the table
        return [pytest.param(error, id="table")]
    return [pytest.param(row, id=f"{row.number:02d}-{row.slug}") for row in rows]


def test_the_table_is_there_and_well_formed():
    rows = read_table()
    assert len(rows) >= MIN_ROWS
    for cli in MAINS:
        assert any(row.cli == cli for row in rows), f"no row for {cli}"
    unknown = sorted({row.setup for row in rows} - set(SETUPS))
    assert not unknown, f"setups the test does not know: {unknown}"


@pytest.mark.parametrize("row", _table_params())
def test_every_row_of_the_table(row, finished_run, tmp_path, capsys):
    if isinstance(row, Exception):
        pytest.fail(f"{DOC}: {row}")
    if row.setup not in SETUPS:
        pytest.fail(f"row {row.number}: unknown setup {row.setup!r}; known: {sorted(SETUPS)}")
    run, out = tmp_path / "RUN", tmp_path / "OUT"
    shutil.copytree(finished_run, run)
    out.mkdir()
    after = SETUPS[row.setup](run, out)
    argv = argv_of(row, run, out)
    run_before, new_paths = snapshot(run), [p for p in named_out_paths(argv, out) if not p.exists()]
    capsys.readouterr()

    status = run_main(row.cli, argv)

    lines = stderr_lines(capsys.readouterr().err)
    assert status == row.exit, f"row {row.number}: exit {status}, the table says {row.exit}; stderr: {lines}"
    prefix = f"python -m {row.cli}: "
    if not (row.cli == "node_rl.compare" and "--runs" in argv):  # compare --runs warns before it fails
        assert len(lines) == 1, f"row {row.number}: one line expected on stderr, got {lines}"
    assert lines, f"row {row.number}: nothing on stderr"
    *warnings, error = lines
    for warning in warnings:
        assert warning.startswith(prefix + "warning: "), f"row {row.number}: not a warning line: {warning!r}"
    if row.warning is not None:
        phrase = with_paths(row.warning, run, out)
        assert any(phrase in warning for warning in warnings), f"row {row.number}: no warning has {phrase!r}: {lines}"
    assert error.startswith(prefix + "error: "), f"row {row.number}: {error!r}"
    message = with_paths(row.message, run, out)
    assert message in error, f"row {row.number}: {message!r} is not in {error!r}"
    if after is not None:
        after()
    if row.exit == 2:  # a refusal changes nothing
        assert snapshot(run) == run_before, f"row {row.number}: the refusal changed files in RUN"
        made = [str(p) for p in new_paths if p.exists()]
        assert not made, f"row {row.number}: the refusal made {made}"
