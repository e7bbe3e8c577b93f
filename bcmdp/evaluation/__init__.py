"""One evaluation protocol for every agent: policies, :func:`evaluate`, result records, statistics.

>>> from bcmdp.evaluation import evaluate
>>> result = evaluate("oracle", "bcmdp/Toy-ZS-v0", split="test", episodes_per_task=5)  # doctest: +SKIP
>>> result.success, result.save("oracle.json")                                          # doctest: +SKIP

Importing this package imports neither torch nor MuJoCo: Stable-Baselines3 is imported only when an SB3
model is loaded, and Meta-World only when a Meta-World env is built. See ``docs/evaluation.md``.
"""

from bcmdp.evaluation.policy import (
    FunctionPolicy,
    OraclePolicy,
    Policy,
    PolicyContext,
    PolicyLoadError,
    RandomPolicy,
    SB3Policy,
    ZeroPolicy,
    as_policy,
    load_policy,
    load_sb3_model,
    policy_defaults,
    register_policy_loader,
    unregister_policy_loader,
)
from bcmdp.evaluation.protocol import (
    DEFAULT_PROTOCOL,
    N_VARIATIONS,
    PROTOCOLS,
    ActionClippedWarning,
    EvaluationProtocol,
    PolicyError,
    PolicyFailure,
    check_episodes_fit,
    check_settings,
    evaluate,
    get_protocol,
    variation_schedule,
)
from bcmdp.evaluation.records import (
    SCHEMA,
    SCHEMA_FILE,
    SCHEMA_VERSION,
    EvaluationResult,
    ResultFileError,
    comparable,
    load_result,
    save_result,
    training_record,
    validate_record,
    with_time_series,
)
from bcmdp.evaluation.report import (
    Comparison,
    ReportError,
    compare,
    plot_learning_curves,
    plot_task_heatmap,
)
from bcmdp.evaluation.stats import (
    final_and_best,
    iqm,
    mean_stderr,
    performance_profile,
    stratified_bootstrap_ci,
    welch_ttest,
)
from bcmdp.evaluation.video import VideoRecorder, check_video_dependencies, video_name

__all__ = [
    "DEFAULT_PROTOCOL",
    "N_VARIATIONS",
    "PROTOCOLS",
    "SCHEMA",
    "SCHEMA_FILE",
    "SCHEMA_VERSION",
    "ActionClippedWarning",
    "Comparison",
    "EvaluationResult",
    "FunctionPolicy",
    "OraclePolicy",
    "Policy",
    "PolicyContext",
    "PolicyError",
    "PolicyFailure",
    "PolicyLoadError",
    "EvaluationProtocol",
    "RandomPolicy",
    "ReportError",
    "ResultFileError",
    "SB3Policy",
    "VideoRecorder",
    "ZeroPolicy",
    "as_policy",
    "check_episodes_fit",
    "check_settings",
    "check_video_dependencies",
    "comparable",
    "compare",
    "evaluate",
    "final_and_best",
    "get_protocol",
    "iqm",
    "load_policy",
    "load_result",
    "load_sb3_model",
    "mean_stderr",
    "performance_profile",
    "policy_defaults",
    "plot_learning_curves",
    "plot_task_heatmap",
    "register_policy_loader",
    "save_result",
    "stratified_bootstrap_ci",
    "training_record",
    "unregister_policy_loader",
    "validate_record",
    "variation_schedule",
    "video_name",
    "welch_ttest",
    "with_time_series",
]
