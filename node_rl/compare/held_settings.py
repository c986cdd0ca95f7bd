"""A grid's run folder belongs to one model and one set of settings: before anything trains, a folder that
holds a run trained with other settings than the grid asks for now is refused.

Without this check, ``compare --set learning_rate=0.001`` and then the same command without ``--set`` in
the same ``--out`` would take the first grid's finished runs as the second's (their folders have the same
names), and tabulate runs of one learning rate under the settings of another.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..ppo.run_files import read_json_object
from ..ppo.config import PPOConfig
from ..ppo.errors import BadRequest
from .settings import learning_settings

# Fields that differ between the runs of one grid cell (how they ran differs too: learning_settings).
PER_RUN = ("seed", "total_timesteps")


def check_held_settings(folder: Path, wanted: PPOConfig) -> None:
    """BadRequest when ``folder`` holds a run whose config.json differs from the resolved config ``wanted``
    in a setting that changes what it learns. A folder without a readable config.json is left to the grid
    (it trains it, or says why it cannot); a field that the run's node-rl version did not have yet is not
    compared."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        return
    try:
        saved = read_json_object(path)
    except BadRequest:
        return
    asked = dataclasses.asdict(wanted)
    differing = [name for name, value in learning_settings(asked).items()
                 if name not in PER_RUN and name in saved and saved[name] != value]
    if differing:
        held = ", ".join(f"{name}={saved[name]!r}" for name in differing)
        now = ", ".join(f"{name}={asked[name]!r}" for name in differing)
        raise BadRequest(f"{folder} holds a run trained with {held}, but this grid asks for {now}: a grid's "
                         "folders are its models' and its settings'; give runs of other settings another --out "
                         "(or a variant, NAME@KEY=VALUE), or delete the folder to train it again")
