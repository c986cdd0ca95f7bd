"""``python -m node_rl.ppo``: the command line of ``node_rl.ppo.train``, one flag per ``PPOConfig`` field."""

from __future__ import annotations

import sys

from ..dataclass_cli import build_parser, flag, parse_given, write_error
from .config import PRESETS, RESUMABLE_OVERRIDES, PPOConfig
from .outcomes import BadRequest, RunStatus, TrainingStopped

PROG = "python -m node_rl.ppo"


def _preset_note(name: str) -> str:
    values = {preset: fields[name] for preset, fields in PRESETS.items()}
    return "default: " + ", ".join(f"{preset} {value}" for preset, value in values.items())


def parser():
    notes = {name: _preset_note(name) for name in PRESETS["classic"] if name != "total_timesteps"}
    notes["total_timesteps"] = ("default: the paper's budget for its six environments, "
                                "else classic 500000, mujoco 1000000")
    notes["resume"] = "that is: " + ", ".join(flag(name) for name in RESUMABLE_OVERRIDES)
    return build_parser(PPOConfig, PROG, "Train PPO or NODE-PPO on a Gymnasium environment.", notes)


def _fail(message: str, status: int) -> None:
    write_error(PROG, message)
    raise SystemExit(status)


def main(argv=None) -> int:
    given = parse_given(parser(), argv)
    # Imported once the flags are parsed: torch and gymnasium take seconds, and --help needs neither.
    from .checks import resumed_config
    from .trainer import train
    try:
        if given.get("resume"):
            config, explicit = resumed_config(given.pop("resume"), given), None
        else:
            config, explicit = PPOConfig(**given), set(given)
        summary = train(config, explicit=explicit)
    except BadRequest as error:  # nothing was trained
        _fail(error, 2)
    except TrainingStopped as error:
        _fail(error, 1)
    except KeyboardInterrupt:
        sys.stderr.write("stopped; the last checkpoint and summary.json are in the run folder\n")
        return 130
    print(f"{summary['status']}: {summary['total_timesteps']:,} steps in {summary['elapsed_s']:.1f} s "
          f"({summary['sps']:,.0f} SPS); mean return of the last episodes {summary['final_return']:.2f}, "
          f"length {summary['final_ep_len']:.1f}; run folder {summary['run_dir']}")
    return 130 if summary["status"] == RunStatus.INTERRUPTED else 0


if __name__ == "__main__":
    raise SystemExit(main())
