"""``PPOConfig``: every setting of a training run, one field each with its docstring.

The command line (``python -m node_rl.ppo --help``) is generated from this class,
so a field's docstring is its flag's help. Fields left at ``None`` are filled in
by ``resolve`` from the environment's hyperparameter preset (``PRESETS``) and,
for the budget, from the paper's per-environment step counts (``PAPER_BUDGETS``).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from typing import Optional

from ..dataclass_cli import base_type
from .checkpoint import is_json_int, is_json_number
from .run_files import JSON_TYPES
from .outcomes import BadRequest

POLICIES = ("mlp", "node")
# Fields that say where a run lives, not what it is: a moved folder keeps its checkpoint.
LOCATION_FIELDS = ("run_dir", "resume")
# What may differ from the saved config when a run is resumed: how it runs, and how long. --help lists them
# under --resume (python -m node_rl.ppo), from here.
RESUMABLE_OVERRIDES = ("total_timesteps", "device", "vector", "progress", "checkpoint_every", "torch_threads",
                       "compile", "track", "wandb_project", "wandb_entity")
VECTOR_MODES = ("sync", "async")
DEVICES = ("cpu", "cuda", "auto")

# Steps each paper run reached (Table 1). Every one is a whole number of 2048-step batches.
PAPER_BUDGETS = {
    "Acrobot-v1": 100_352,
    "LunarLander-v3": 1_001_472,
    "HalfCheetah-v5": 15_007_744,
    "Ant-v5": 30_015_488,
    "Humanoid-v5": 15_001_600,
    "HumanoidStandup-v5": 15_007_744,
}

# "classic" is for classic-control and Box2D tasks: 8 envs x 128 steps (1024-step batches divide the
# paper's Acrobot and LunarLander budgets), 4 epochs of 32-sample minibatches, observation
# normalization and reward scaling (which a torso shared by actor and critic needs: unscaled
# value losses swamp the policy). "mujoco" is
# CleanRL's ppo_continuous_action.py: 1 env x 2048 steps, 10 epochs of 32 minibatches,
# observation normalization and reward scaling.
PRESETS = {
    "classic": dict(num_envs=8, num_steps=128, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95,
                    num_minibatches=32, update_epochs=4, ent_coef=0.01, normalize_observation=True,
                    normalize_reward=True, total_timesteps=500_000),
    "mujoco": dict(num_envs=1, num_steps=2048, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95,
                   num_minibatches=32, update_epochs=10, ent_coef=0.0, normalize_observation=True,
                   normalize_reward=True, total_timesteps=1_000_000),
}

# Fields added after run folders were first written that only say how a run is logged, not what it learned:
# a config.json written before them (results/ and docs/results/ keep such runs) reads with their defaults.
# Any other missing field is refused.
ADDED_LOGGING_FIELDS = ("track", "wandb_project", "wandb_entity", "exp_name")
# A run from before compare's variants (NAME@KEY=VALUE) is its model's own run: variant None.
ADDED_IDENTITY_FIELDS = ("variant",)
# A run from before --compile ran eagerly, as compile=False does (results/table1's runs are such).
ADDED_SPEED_FIELDS = ("compile",)


@dataclass
class PPOConfig:
    # -- what to train ---------------------------------------------------------------------
    env_id: str = "Acrobot-v1"
    """Gymnasium environment id (any registered id; its spaces pick the networks' shapes)"""
    policy: str = "node"
    """actor-critic torso: 'mlp' (PPO baseline) or 'node' (encoder -> neural ODE -> decoder, NODE-PPO)"""
    solver: str = "rk4"
    """integration method of the 'node' torso: any name from node_rl.solvers.available()"""
    total_timesteps: Optional[int] = None
    """environment steps to train for (whole updates of num_envs x num_steps)"""
    seed: int = 1
    """seed of the environments (env i gets seed + i) and of torch"""
    max_episode_steps: Optional[int] = None
    """cut episodes after this many steps, as a time-limit truncation (default: the environment's own limit)"""
    preset: Optional[str] = None
    """hyperparameter preset, 'classic' or 'mujoco' (default: 'mujoco' for MuJoCo environments, else 'classic')"""
    variant: Optional[str] = None
    """the model variant this run trains, as python -m node_rl.compare names it (NAME@KEY=VALUE,..., e.g.
    node-rk4@ode_steps=4) and shows it in its tables; compare sets it, and it must match the run's settings"""

    # -- networks --------------------------------------------------------------------------
    hidden: int = 64
    """width of the MLP layers, and of the features the ODE block decodes to"""
    latent_dim: int = 16
    """size of the neural ODE's latent state ('node' only)"""
    ode_hidden: int = 64
    """width of the neural ODE vector field's hidden layer ('node' only)"""
    ode_steps: Optional[int] = None
    """steps of a fixed-step solver over [0, t1] (default 1: for rk4, 4 field evaluations per forward pass);
    adaptive solvers take --rtol/--atol instead"""
    ode_t1: float = 1.0
    """integration time of the neural ODE ('node' only)"""
    rtol: float = 1e-3
    """relative tolerance of an adaptive solver ('node' only)"""
    atol: float = 1e-4
    """absolute tolerance of an adaptive solver ('node' only)"""
    adjoint: Optional[str] = None
    """how gradients pass the ODE: none (backpropagate through the solver), 'backsolve' or 'checkpoint'"""
    separate_torsos: bool = False
    """give the actor and the critic an ODE block each instead of sharing one (the paper shares)"""

    # -- rollouts --------------------------------------------------------------------------
    num_envs: Optional[int] = None
    """parallel environments"""
    num_steps: Optional[int] = None
    """steps per environment in each rollout; the batch is num_envs * num_steps"""
    vector: str = "sync"
    """'sync' steps the environments in this process, 'async' in one subprocess each"""
    normalize_observation: Optional[bool] = None
    """normalize observations by their running mean and std"""
    normalize_reward: Optional[bool] = None
    """scale rewards by the running std of the discounted return"""
    observation_clip: float = 10.0
    """clip normalized observations to [-c, c]"""
    reward_clip: float = 10.0
    """clip scaled rewards to [-c, c]"""

    # -- the PPO update --------------------------------------------------------------------
    learning_rate: Optional[float] = None
    """Adam learning rate"""
    anneal_lr: bool = True
    """decay the learning rate linearly over the run (update k of n runs at lr * (1 - (k-1)/n))"""
    gamma: Optional[float] = None
    """discount factor"""
    gae_lambda: Optional[float] = None
    """lambda of generalized advantage estimation"""
    num_minibatches: Optional[int] = None
    """minibatches per epoch; must divide the batch"""
    update_epochs: Optional[int] = None
    """passes over the batch per update"""
    norm_adv: bool = True
    """normalize advantages within each minibatch"""
    clip_coef: float = 0.2
    """PPO's surrogate clipping coefficient"""
    clip_vloss: bool = True
    """clip the value loss around the rollout's values, as in the PPO paper's code"""
    ent_coef: Optional[float] = None
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """clip the global gradient norm to this"""
    target_kl: Optional[float] = None
    """stop an update's epochs early once the approximate KL exceeds this (default: never)"""

    # -- running ---------------------------------------------------------------------------
    device: str = "cpu"
    """'cpu', 'cuda' or 'auto' (cuda when available); small networks usually run fastest on cpu"""
    torch_threads: int = 1
    """CPU threads for torch (one is fastest for networks this small, and leaves cores to the envs)"""
    compile: bool = False
    """compile PPO's minibatch loss and its backward, and a fixed-grid NODE torso's rollout forward, with
    torch.compile (needs a C++ compiler on CPU): seconds of compiling at the start, then faster updates (see
    docs/ppo.md, Speed); falls back to eager if it fails"""
    run_dir: Optional[str] = None
    """folder for this run's logs, checkpoints and summary (default: a new runs/<env>__<model>__<seed>__<time>)"""
    resume: Optional[str] = None
    """continue the run in this folder from its last checkpoint, with its config; only how it runs and for how
    long may change (RESUMABLE_OVERRIDES)"""
    checkpoint_every: int = 10
    """write a checkpoint every this many updates (and always at the end)"""
    progress: bool = True
    """show a progress bar (steps, recent return, SPS, ETA)"""

    # -- tracking (CleanRL's flags) ----------------------------------------------------------
    track: bool = False
    """log the run to Weights & Biases too (its TensorBoard scalars and this config; needs pip install
    'node-rl[wandb]'); a resumed run is a new W&B run of the same name and group"""
    wandb_project: str = "node-rl"
    """the W&B project of a --track run"""
    wandb_entity: Optional[str] = None
    """the W&B team or user of a --track run (default: your W&B default entity)"""
    exp_name: Optional[str] = None
    """the experiment's name: it replaces the model in the default run folder
    (runs/<env>__<exp_name>__<seed>__<time>) and is the W&B group of a --track run"""

    def resolve(self, preset_name: str) -> "PPOConfig":
        """A copy with the preset's values wherever this config has None, and the paper's budget."""
        if preset_name not in PRESETS:
            raise BadRequest(f"--preset must be one of {sorted(PRESETS)}, got {preset_name!r}")
        values = {"preset": preset_name}
        for name, value in PRESETS[preset_name].items():
            if getattr(self, name) is None:
                values[name] = PAPER_BUDGETS.get(self.env_id, value) if name == "total_timesteps" else value
        return dataclasses.replace(self, **values)

    @classmethod
    def from_saved(cls, values, source: str = "config.json") -> "PPOConfig":
        """The config a run folder's config.json records; BadRequest naming ``source`` for anything else.

        Every field must be there with its type (a missing ``env_id`` must not fall back to the default);
        keys this version does not know are ignored. Ranges are checked where the config is used."""
        if not isinstance(values, dict):
            raise BadRequest(f"{source} holds a JSON {JSON_TYPES.get(type(values), type(values).__name__)}, "
                             "not an object of settings")
        fields = dataclasses.fields(cls)
        added_later = ADDED_LOGGING_FIELDS + ADDED_IDENTITY_FIELDS + ADDED_SPEED_FIELDS
        values = {**{field.name: field.default for field in fields if field.name in added_later}, **values}
        missing = [field.name for field in fields if field.name not in values]
        if missing:
            raise BadRequest(f"{source} lacks {', '.join(missing)} (not a node-rl run's config, or edited)")
        hints = typing.get_type_hints(cls)
        for field in fields:
            _check_saved_type(field.name, values[field.name], hints[field.name], source)
        return cls(**{field.name: values[field.name] for field in fields})

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        return self.total_timesteps // self.batch_size

    def learning_rate_at(self, iteration: int) -> float:
        """The learning rate of update ``iteration`` (0 for the first): with ``anneal_lr``, CleanRL's linear decay
        to zero over the budget's updates."""
        if not self.anneal_lr:
            return self.learning_rate
        return (1.0 - iteration / self.num_iterations) * self.learning_rate

    @property
    def steps_to_train(self) -> int:
        """The budget in whole updates, the steps training takes: 15,000,000 is 14,999,552 at 2,048 a batch."""
        return self.num_iterations * self.batch_size


def _check_saved_type(name: str, value, annotation, source: str) -> None:
    kind, optional = base_type(annotation)
    if value is None and optional:
        return
    ok = {float: is_json_number, int: is_json_int}.get(kind, lambda v: isinstance(v, kind))(value)
    if not ok:
        expected = f"{'an' if kind is int else 'a'} {kind.__name__}{' or null' if optional else ''}"
        raise BadRequest(f"{source}: {name} must be {expected}, got {json.dumps(value)}")


# What a training budget comes to, said once at the start: a budget that is not a whole number of
# updates trains fewer steps than asked, and a resume of a finished run has nothing left to train.

def _plural(count: int, word: str) -> str:
    return f"{count:,} {word}" if count == 1 else f"{count:,} {word}s"


def rounding_notice(config: PPOConfig) -> Optional[str]:
    """The one line that says a budget is rounded down to whole updates; None when nothing is rounded."""
    if config.total_timesteps % config.batch_size == 0:
        return None
    updates = config.num_iterations
    return (f"--total-timesteps {config.total_timesteps:,} is not a whole number of {config.batch_size:,}-step "
            f"updates ({_plural(config.num_envs, 'env')} x {_plural(config.num_steps, 'step')}): training "
            f"{config.steps_to_train:,} steps ({_plural(updates, 'update')})")


def is_finished(config: PPOConfig, state: dict) -> bool:
    """The checkpoint has trained every update of the (resumed) budget."""
    return state["iteration"] >= config.num_iterations


def nothing_to_train_notice(run_dir, config: PPOConfig, state: dict) -> str:
    more = (state["iteration"] + 1) * config.batch_size
    return (f"nothing to train: {run_dir} is finished at {state['global_step']:,} steps; pass a larger "
            f"--total-timesteps (at least {more:,} for one more update)")
