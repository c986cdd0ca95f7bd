"""The episode record (record/*.csv chunks): what compare's tables and plots read, kept without the event
files, written a chunk per session and never rewritten (issue 26's long grid commits these, not events)."""

import shutil

import numpy as np
import pytest

from node_rl.compare import curve_chunks, record
from node_rl.compare.curve_chunks import episode_series, export
from node_rl.compare.run_records import mean_nfe
from node_rl.ppo import PPOConfig, resumed_config, train

from ppo_helpers import TINY_CONFIG, event_files

TAGS = ("charts/episodic_return", "charts/episodic_length", "ode/nfe", "losses/approx_kl", "losses/clipfrac",
        "losses/entropy")


def series(folder) -> dict:
    return {tag: episode_series(folder, tag) for tag in TAGS}


def same(left: dict, right: dict) -> None:
    for tag in TAGS:
        for a, b in zip(left[tag], right[tag]):
            np.testing.assert_array_equal(a, b, err_msg=tag)


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory):
    """A NODE run trained in two sessions, with a chunk exported after each: ``(folder, series from the events,
    the chunks after session one)``."""
    folder = tmp_path_factory.mktemp("record") / "run"
    config = PPOConfig(env_id="CartPole-v1", policy="node", total_timesteps=256, run_dir=str(folder), **TINY_CONFIG)
    train(config, stop_after_iterations=4)
    first = export(folder)
    train(resumed_config(str(folder), {}))
    return folder, first


def test_each_session_adds_chunks_and_none_is_rewritten(two_sessions):
    folder, first = two_sessions
    assert sorted(p.name.split("-")[0] for p in first) == ["episodes", "nfe", "updates"]
    contents = {path: path.read_text() for path in first}
    second = export(folder)
    assert len(second) == 3 and not set(second) & set(first)
    assert all(path.read_text() == text for path, text in contents.items())
    assert export(folder) == []  # nothing new since
    for kind in ("nfe", "updates"):
        ranges = [(first, last) for first, last, _ in curve_chunks._chunks(folder, kind)]
        assert ranges == [(32, 128), (160, 256)], kind  # an update every 32 steps; the stop after update 4


def test_the_record_alone_gives_what_the_events_gave(two_sessions, tmp_path):
    folder, _ = two_sessions
    from_events = series(folder)
    assert len(from_events["charts/episodic_return"][0]) > 0
    moved = tmp_path / "run"
    shutil.copytree(folder, moved)
    for path in event_files(moved):  # a new machine: the committed record, no events
        path.unlink()
    same(series(moved), from_events)
    assert mean_nfe(moved) == mean_nfe(folder)


def test_events_after_the_record_are_read_on_top(two_sessions, tmp_path):
    folder, first = two_sessions
    partial = tmp_path / "run"
    shutil.copytree(folder, partial)
    for path in (partial / "record").glob("*.csv"):
        if path.name not in {p.name for p in first}:
            path.unlink()  # only session one's chunks: session two still comes from its events
    same(series(partial), series(folder))


def test_the_updates_chunks_hold_each_updates_diagnostics_as_logged(two_sessions):
    folder, _ = two_sessions
    table = curve_chunks.recorded(folder, "updates")
    assert table.shape == (8, 4)  # 256 steps, an update every 32, and step,approx_kl,clipfrac,entropy
    for column, tag in enumerate(("losses/approx_kl", "losses/clipfrac", "losses/entropy"), start=1):
        steps, values = curve_chunks.event_series(folder, tag)
        np.testing.assert_array_equal(table[:, 0], steps, err_msg=tag)
        np.testing.assert_array_equal(table[:, column], values, err_msg=tag)  # repr-exact, as the events hold them
    assert (table[:, 2] >= 0).all() and (table[:, 2] <= 1).all()  # clip fractions


def test_a_damaged_chunk_is_named(two_sessions, tmp_path):
    folder, _ = two_sessions
    damaged = tmp_path / "run"
    shutil.copytree(folder, damaged)
    chunk = sorted((damaged / "record").glob("episodes-*.csv"))[0]
    chunk.write_text("step,return,length\n1,2\n")
    with pytest.raises(ValueError, match="episode record"):
        episode_series(damaged, "charts/episodic_return")


def test_the_command_exports_every_run_of_a_grid(two_sessions, tmp_path, capsys):
    folder, _ = two_sessions
    grid = tmp_path / "grid"
    shutil.copytree(folder, grid / "a" / "seed-1")
    shutil.rmtree(grid / "a" / "seed-1" / "record")
    assert record.main([str(grid)]) == 0
    printed = capsys.readouterr().out.split()
    assert len(printed) == 3 and all("record" in line for line in printed)
