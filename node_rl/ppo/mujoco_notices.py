"""MuJoCo's compiler prints one deprecation notice about HalfCheetah's own model file on every env creation.

``WARNING: compiler attribute 'settotalmass' is deprecated ...`` comes from gymnasium's
``half_cheetah.xml``, not from anything a user wrote or can change, and a training run
makes envs many times (every env, every evaluation). MuJoCo's warning hook lets exactly
that message be dropped; every other MuJoCo warning is printed as MuJoCo prints it.
"""

from __future__ import annotations

import sys

# The start of the one message dropped (MuJoCo 3.3+ with gymnasium's HalfCheetah model).
DROPPED = ("compiler attribute 'settotalmass' is deprecated",)
_installed = False


def _print_unless_dropped(message: str) -> None:
    if not message.startswith(DROPPED):
        sys.stderr.write(f"WARNING: {message}\n")
        sys.stderr.flush()


def drop_model_file_notices() -> None:
    """Installs the filter once per process, unless MuJoCo is absent or someone installed a hook of their own."""
    global _installed
    if _installed:
        return
    _installed = True
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_print_unless_dropped)
