"""Returns and lengths of finished training episodes, in the environments' own reward units."""

from __future__ import annotations

from collections import deque

import numpy as np

from .checkpoint import array_of

RECENT = 100  # summary.json's final_return is the mean over this many last episodes


class EpisodeTracker:
    def __init__(self, num_envs: int):
        self.returns = np.zeros(num_envs, np.float64)
        self.lengths = np.zeros(num_envs, np.int64)
        self.recent_returns: deque = deque(maxlen=RECENT)
        self.recent_lengths: deque = deque(maxlen=RECENT)
        self.finished = 0

    def step(self, reward: np.ndarray, episode_end: np.ndarray) -> list[tuple[float, int]]:
        """Adds one step's raw rewards; returns ``(return, length)`` of each episode that ended."""
        self.returns += reward
        self.lengths += 1
        ended = []
        for i in np.flatnonzero(episode_end):
            ended.append((float(self.returns[i]), int(self.lengths[i])))
            self.returns[i], self.lengths[i] = 0.0, 0
        for episode_return, length in ended:
            self.recent_returns.append(episode_return)
            self.recent_lengths.append(length)
        self.finished += len(ended)
        return ended

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.recent_returns)) if self.recent_returns else float("nan")

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.recent_lengths)) if self.recent_lengths else float("nan")

    def state_dict(self) -> dict:
        return {"returns": self.returns.copy(), "lengths": self.lengths.copy(), "finished": self.finished,
                "recent_returns": list(self.recent_returns), "recent_lengths": list(self.recent_lengths)}

    def load_state_dict(self, state: dict) -> None:
        self.returns, self.lengths = array_of(state["returns"]), array_of(state["lengths"])
        self.finished = int(state["finished"])
        self.recent_returns = deque(state["recent_returns"], maxlen=RECENT)
        self.recent_lengths = deque(state["recent_lengths"], maxlen=RECENT)
