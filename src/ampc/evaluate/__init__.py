"""One evaluator for every learner (SPEC section 5), its plots and the HTML report.

``evaluate(policy_act, teacher, config)`` simulates the MPC (cached on disk) and the
policy from the same seeded initial states and returns the ``metrics.json`` dictionary (an
:class:`Evaluation`, which also keeps the rollouts for the state plots).
"""

from ampc.evaluate.config import EvaluationConfig, evaluation_states
from ampc.evaluate.evaluator import MPC, Evaluation, clipped_lqr_act, evaluate, success_upper_bound
from ampc.evaluate.metrics import (
    closed_loop_cost, control_rmse, diverged, episode_success, json_ready, summary, target_half_widths,
)
from ampc.evaluate.plots import REPORT_TABLE1, plot_rmse_by_iteration, plot_state_comparison
from ampc.evaluate.reference import (
    default_cache_dir, load_rollout, mpc_reference, reference_key, save_rollout,
)
from ampc.evaluate.report import Table, metrics_tables, table_html, write_report

__all__ = [
    "MPC", "REPORT_TABLE1", "Evaluation", "EvaluationConfig", "Table", "closed_loop_cost",
    "clipped_lqr_act", "control_rmse", "default_cache_dir", "diverged", "episode_success",
    "evaluate", "evaluation_states", "json_ready", "load_rollout",
    "metrics_tables", "mpc_reference", "plot_rmse_by_iteration", "plot_state_comparison",
    "reference_key", "save_rollout", "success_upper_bound", "summary", "table_html", "target_half_widths",
    "write_report",
]
