"""node_rl.compare: the paper's Table 1 and Figure 4 over several seeds.

    python -m node_rl.compare --env-id Acrobot-v1 --models ppo node-euler node-rk4 --seeds 1 2 3 --out runs/acrobot
    python -m node_rl.compare ... --jobs 4                               # four runs at once (docs/scale-out.md)
    python -m node_rl.compare --runs runs/acrobot --out runs/acrobot     # tabulate runs that already exist
"""

from .grid import run_grid, train_grid
from .plan import GridResult, GridRun, check_grid, plan_grid, run_dir
from .models import model_settings
from .records import RunRecord, find_runs, read_run
from .table import rows

__all__ = ["GridResult", "GridRun", "RunRecord", "check_grid", "find_runs", "model_settings", "plan_grid", "read_run",
           "rows", "run_dir", "run_grid", "train_grid"]
