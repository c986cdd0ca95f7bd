"""Training settings given to a grid as text, ``KEY=VALUE``: ``--set KEY=VALUE`` for every model, and the
``@KEY=VALUE,...`` of a model variant (``variants.py``).

Keys are ``PPOConfig``'s own fields (``ode_steps``, ``learning_rate``, ``latent_dim``...; ``ode-steps`` is
read as ``ode_steps``), values are parsed as ``python -m node_rl.ppo`` parses that field's flag. The grid
itself owns some fields (the environment, the seed, the budget, the model, where runs live and how they
are launched): those have their own flags and are refused here, naming the flag to use. Ranges and
combinations are checked later, with every run of the grid (``plan.check_grid``).
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import typing

from ..dataclass_cli import base_type, value_parser
from ..ppo.config import LOCATION_FIELDS, PPOConfig
from ..ppo.outcomes import BadRequest

# How a run ran, not what it learned: copies of one run may differ here (tracked to W&B or not, under any
# exp_name), and none of these can make a model variant.
HOW_IT_RAN = (*LOCATION_FIELDS, "progress", "checkpoint_every", "torch_threads", "vector", "device", "compile",
              "track", "wandb_project", "wandb_entity", "exp_name")


def learning_settings(settings: dict) -> dict:
    """A run's settings (config.json, or a config as a dict) less how it ran: what it learned with."""
    return {name: value for name, value in settings.items() if name not in HOW_IT_RAN}

# Fields a grid sets through its own flags, and the flag (or the reason) to give instead.
GRID_OWNED = {
    "env_id": "--env-id", "seed": "--seeds", "total_timesteps": "--total-timesteps",
    "policy": "the model name ('ppo' or 'node-<solver>')", "solver": "the model name ('node-<solver>')",
    "variant": "the model name (NAME@KEY=VALUE)", "run_dir": "--out", "resume": "the grid, which resumes what is there",
    "progress": "--no-progress", "torch_threads": "--torch-threads", "checkpoint_every": "--checkpoint-every",
    "compile": "--compile", "device": "--gpus-per-run (with --ray)",
}

_FIELDS = {field.name: field for field in dataclasses.fields(PPOConfig)}
_HINTS = typing.get_type_hints(PPOConfig)


def settable() -> list[str]:
    """The fields a grid may set, in PPOConfig's order."""
    return [name for name in _FIELDS if name not in GRID_OWNED]


def parse_setting(text: str, where: str) -> tuple[str, object]:
    """``(field, value)`` of one ``KEY=VALUE``; BadRequest naming ``where`` (the flag or the model it came
    from) and what is allowed."""
    key, equals, raw = text.partition("=")
    key = key.strip().replace("-", "_")
    if not equals or not key:
        raise BadRequest(f"{where}: expected KEY=VALUE (e.g. ode_steps=4), got {text!r}")
    if key in GRID_OWNED:
        raise BadRequest(f"{where}: {key} is the grid's to set: use {GRID_OWNED[key]}")
    if key not in _FIELDS:
        close = difflib.get_close_matches(key, settable(), n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        raise BadRequest(f"{where}: unknown setting {key!r}; {hint}settings are the fields of "
                         f"python -m node_rl.ppo --help: {', '.join(settable())}")
    kind, optional = base_type(_HINTS[key])
    try:
        value = value_parser(kind, optional)(raw.strip())
    except argparse.ArgumentTypeError as error:
        raise BadRequest(f"{where}: {key}: {error}") from None
    return key, value


def parse_settings(texts, where: str) -> dict:
    """``{field: value}`` of several ``KEY=VALUE`` (each key once), in PPOConfig's field order."""
    settings = {}
    for text in texts:
        key, value = parse_setting(text, where)
        if key in settings:
            raise BadRequest(f"{where}: {key} is set more than once")
        settings[key] = value
    return {name: settings[name] for name in _FIELDS if name in settings}


def value_text(value) -> str:
    """A setting's value as a grid writes it back: as the command line would read it, one spelling each
    (``true``, ``none``, ``0.001``)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)
