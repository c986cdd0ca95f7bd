"""node_rl.compare: the paper's Table 1 and Figure 4 over several seeds.

    python -m node_rl.compare --env-id Acrobot-v1 --models ppo node-euler node-rk4 --seeds 1 2 3 --out runs/acrobot
    python -m node_rl.compare ... --jobs 4                               # four runs at once (docs/scale-out.md)
    python -m node_rl.compare --runs runs/acrobot --out runs/acrobot     # tabulate runs that already exist
"""

from typing import TYPE_CHECKING

from ..lazy_names import lazy_names

# The names load on first use (PEP 562): planning a grid imports torch and every solver backend, which
# tabulating finished runs (compare --runs) does not need.
_WHERE = {"run_grid": ".scheduler", "train_grid": ".scheduler", "GridResult": ".plan", "GridRun": ".plan",
          "check_grid": ".plan", "plan_grid": ".plan", "run_dir": ".plan", "model_settings": "..ppo.model_names",
          "RunRecord": ".run_records", "find_runs": ".run_records", "read_run": ".run_records", "rows": ".table"}

if TYPE_CHECKING:  # what type checkers and the API reference read of the lazy names below
    from ..ppo.model_names import model_settings
    from .plan import GridResult, GridRun, check_grid, plan_grid, run_dir
    from .run_records import RunRecord, find_runs, read_run
    from .scheduler import run_grid, train_grid
    from .table import rows

__all__ = ["GridResult", "GridRun", "RunRecord", "check_grid", "find_runs", "model_settings", "plan_grid", "read_run",
           "rows", "run_dir", "run_grid", "train_grid"]


__getattr__, __dir__ = lazy_names(__name__, _WHERE, globals())
