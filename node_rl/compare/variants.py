"""Model variants: ``NAME@KEY=VALUE[,KEY=VALUE...]``, a model of the grid with settings of its own, such as
``node-rk4@ode_steps=4`` or ``node-rk4@latent_dim=32,hidden=128`` (an ablation).

A variant's name is its identity everywhere: its runs' folder (``OUT/<env>/node-rk4@ode_steps=4/seed-1``),
its table row, the runs a grid resumes, and which runs count as copies of each other. The name is written
one way only, whatever the spelling given: settings in PPOConfig's field order, values as the command line
reads them (``node-rk4@hidden=128,latent_dim=32``), so that two spellings of one variant are one model.
Each run records the name in its config.json (``variant``), which is where ``compare --runs`` reads it
from; a name that does not match the run's own settings is refused.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..ppo.outcomes import BadRequest
from ..ppo.model_names import model_of, model_settings
from .settings import HOW_IT_RAN, parse_settings, value_text

MARK = "@"
_RESERVED = (",", "=", MARK)  # they separate a variant's settings, so no value may hold one


@dataclass(frozen=True)
class Variant:
    base: str  # 'ppo' or 'node-<solver>'
    settings: tuple  # ((field, value), ...) in PPOConfig's field order; empty for the model itself

    @property
    def name(self) -> str:
        if not self.settings:
            return self.base
        return self.base + MARK + ",".join(f"{key}={value_text(value)}" for key, value in self.settings)

    def run_settings(self) -> dict:
        """The PPOConfig fields this variant's runs get: its model's, its own, and its name."""
        return {**model_settings(self.base), **dict(self.settings), "variant": self.name if self.settings else None}


def parse_model(text: str) -> Variant:
    """The model or variant a ``--models`` entry names; BadRequest saying what is wrong and what is allowed."""
    base, mark, rest = text.partition(MARK)
    model_settings(base)  # an unknown model is refused in its own words
    if not mark:
        return Variant(base, ())
    if not rest.strip(","):
        raise BadRequest(f"model {text!r} has no settings after {MARK!r}; write a variant as "
                         f"{base}{MARK}KEY=VALUE[,KEY=VALUE...], e.g. {base}{MARK}hidden=128")
    where = f"model {text!r}"
    settings = parse_settings(rest.split(","), where)
    for key, value in settings.items():
        if key in HOW_IT_RAN:
            raise BadRequest(f"{where}: {key} changes how a run ran, not what it learns, so it cannot make a "
                             "variant; give it to the whole grid with --set")
        if isinstance(value, str) and any(mark in value for mark in _RESERVED):
            raise BadRequest(f"{where}: {key}'s value cannot hold ',', '=' or '@' in a variant")
    return Variant(base, tuple(settings.items()))


def canonical(models) -> list[str]:
    """Each ``--models`` entry by its one name (BadRequest for one that names no model)."""
    return [parse_model(model).name for model in models]


def model_of_run(config: dict, source: str) -> str:
    """The model or variant name of a run from its config.json (``source`` names the file in errors)."""
    base = model_of(config)
    name = config.get("variant")
    if name is None:
        return base
    if not isinstance(name, str):
        raise BadRequest(f"{source}: 'variant' should be a model variant's name or null, not {name!r}")
    try:
        variant = parse_model(name)
    except BadRequest as error:
        raise BadRequest(f"{source}: 'variant' {name!r} is not a variant's name ({error})") from None
    differing = [key for key, value in variant.settings if config.get(key) != value]
    if variant.base != base or differing:
        what = (f"it is a {base} run" if variant.base != base
                else "the run has " + ", ".join(f"{key}={config.get(key)!r}" for key in differing))
        raise BadRequest(f"{source}: 'variant' {name!r} does not match the run's own settings ({what}): "
                         "config.json was edited, or the variant was named by hand")
    return variant.name
