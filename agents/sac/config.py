"""Multi-task SAC hyperparameters: one frozen dataclass, the single source of defaults."""

from __future__ import annotations

from dataclasses import dataclass

from agents.common.config import Config

LOG_STD_BOUNDING = ("clamp", "tanh")
INITS = ("orthogonal", "xavier_uniform")
BATCH_SAMPLING = ("per_task", "uniform")
SQUASH_LOG_DET = ("exact", "floored")
COMPILE_MODES = (None, "default", "reduce-overhead", "max-autotune")


@dataclass(frozen=True)
class SACConfig(Config):
    """Multi-task SAC (Meta-World's MT-SAC as used in the CARE paper, appendix tables 1-2).

    Defaults are the paper's where it states them; where it does not, the reference implementation's
    value is used and marked "(ref)". ``docs/agents.md`` has the table beside the paper's column.
    """

    name: str = "sac"
    """The method (``agents.registry.METHODS``) this config belongs to; ``make_agent`` builds its parts."""
    hidden_dim: int = 400
    """Units per hidden layer of actor and critics (paper: 400)."""
    hidden_layers: int = 3
    """Hidden layers of actor and critics (paper: three fully connected layers, ReLU)."""
    task_input: str = "one_hot"
    """What tells the networks the task: ``"one_hot"`` appends a one-hot task id to the state (MT-SAC),
    ``"none"`` gives the state only (single-task use)."""
    multi_head: bool = False
    """``False``: one actor and one pair of critics shared by every task (multi-task SAC). ``True``: their
    output layers hold one head per task and each sample is read from its own task's head (multi-headed
    SAC, Meta-World's MT-MHSAC and the CARE paper's "Multi-headed SAC"; with CARE, the paper's CARE +
    multi-headed SAC)."""
    batch_per_task: int = 128
    """Transitions sampled per task per update (paper: batch 128 x number of tasks)."""
    init_steps: int = 1500
    """Vector-env steps of uniformly random actions before learning starts (paper: 1500)."""
    updates_per_step: int = 1
    """Gradient updates per vector-env step (paper: 1 env step / 1 training step)."""
    warmup_update_burst: bool = False
    """At the first learning step, make ``init_steps`` updates at once, then ``updates_per_step`` per step
    (the released code's training loop; bcmdp and the paper: ``updates_per_step`` from the start)."""
    batch_sampling: str = "per_task"
    """``per_task``: every update draws ``batch_per_task`` transitions from each task (bcmdp; the paper's
    "batch size 128 x number of tasks"); ``uniform``: the same number drawn uniformly from all stored
    transitions whatever their task (the released code's single replay buffer)."""
    buffer_capacity: int = 1_000_000
    """Replay capacity in transitions, split evenly over the task ids (ref: 1M)."""
    discount: float = 0.99
    """Discount gamma (paper: 0.99)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this in the critic target (paper: 1.0)."""
    tau: float = 0.005
    """Polyak rate of the target critics (ref ``critic_tau``: 0.005)."""
    encoder_tau: float | None = None
    """Polyak rate of the target encoder (a method's encoder copy that encodes the critic target's next
    observation); None: ``tau`` (bcmdp). The released code uses ``encoder_tau`` 0.05."""
    actor_lr: float = 3e-4
    """Adam learning rate of the policy (paper: 3e-4)."""
    actor_betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas of the policy (paper: (0.9, 0.999))."""
    critic_lr: float = 3e-4
    """Adam learning rate of the Q functions (paper: 3e-4)."""
    critic_betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas of the Q functions (paper: (0.9, 0.999))."""
    alpha_lr: float = 3e-4
    """Adam learning rate of the per-task log temperature (not in the paper; ref: 3e-4)."""
    alpha_betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas of the temperature (not in the paper; ref: (0.9, 0.999))."""
    init_temperature: float = 1.0
    """Initial temperature alpha of every task (not in the paper; ref: 1.0)."""
    target_entropy: float | None = None
    """Target entropy of the temperature loss; ``None`` means -|A| (SAC's heuristic)."""
    log_std_min: float = -20.0
    """Lower bound of the policy's log standard deviation (ref: -20)."""
    log_std_max: float = 2.0
    """Upper bound of the policy's log standard deviation (ref: 2)."""
    log_std_bounding: str = "clamp"
    """How the actor's log-std output is kept in ``[log_std_min, log_std_max]``: ``"clamp"`` (bcmdp; the
    paper does not say) or ``"tanh"``: ``min + (max - min) (tanh(x) + 1) / 2``, a smooth squashing
    (the released code, ``mtrl/agent/components/actor.py``)."""
    squash_log_det: str = "exact"
    """The tanh squashing's term ``log(1 - tanh(u)^2)`` in the policy's log-density: ``"exact"`` (bcmdp;
    ``2 (log 2 - u - softplus(-2u))``, exact for any ``u``) or ``"floored"``: ``log(relu(1 - a^2) + 1e-6)``
    of the squashed action ``a`` (the released code, ``mtrl/agent/components/actor.py``, ``_squash``),
    which stops near ``log(1e-6)`` per action dimension once the action saturates (``|u|`` above about 7)."""
    init: str = "orthogonal"
    """Weight initialisation of every linear layer, biases zero: ``"orthogonal"`` (bcmdp; the paper does not
    say) or ``"xavier_uniform"`` (the released code's ``weight_init``)."""
    actor_update_freq: int = 1
    """Update the actor and temperature every this many critic updates (ref: 1)."""
    critic_target_update_freq: int = 1
    """Polyak-update the targets every this many critic updates (ref: 1)."""
    bf16: bool | None = None
    """Run forward and backward matmuls under bfloat16 autocast (weights, optimiser state and losses stay
    float32). ``None`` (auto): on where the device has fast bf16 matmuls (a CPU with AMX, a CUDA GPU
    with bf16 support), off elsewhere. About 2.5x faster updates on the AMX dev CPUs; its learning
    effect on the toy suite is measured in docs/agents.md."""
    num_threads: int | None = None
    """If set, ``torch.set_num_threads`` at agent construction (process-wide). ``None`` leaves torch's
    default. On the 2-vCPU dev machines 1 thread was as fast as 2 (see benchmarks/bench_updates.py)."""
    compile_mode: str | None = None
    """``torch.compile`` the networks' forward passes (their backward comes compiled with them) with this
    mode: ``"default"``, ``"reduce-overhead"`` (CUDA graphs, against the launch overhead of a GPU) or
    ``"max-autotune"``; ``None`` runs eagerly. Off by default: on the dev CPUs compiled updates were
    slower than eager ones (AVX2 EPYC 0.83x after about 2.5 min of compiling; AMX Xeon, torch 2.13, 0.56x
    to 0.82x, as inductor keeps the ReLU masks as slow bool tensors; docs/agents.md, "Speed"). Changes no
    maths, but fused kernels round differently, so a run keeps its mode when resumed."""

    def __post_init__(self) -> None:
        if self.task_input not in ("one_hot", "none"):
            raise ValueError(f"task_input must be 'one_hot' or 'none', got {self.task_input!r}")
        if self.log_std_min >= self.log_std_max:
            raise ValueError("log_std_min must be below log_std_max")
        if self.log_std_bounding not in LOG_STD_BOUNDING:
            raise ValueError(f"log_std_bounding must be in {LOG_STD_BOUNDING}, not {self.log_std_bounding!r}")
        if self.squash_log_det not in SQUASH_LOG_DET:
            raise ValueError(f"squash_log_det must be in {SQUASH_LOG_DET}, not {self.squash_log_det!r}")
        if self.batch_sampling not in BATCH_SAMPLING:
            raise ValueError(f"batch_sampling must be in {BATCH_SAMPLING}, not {self.batch_sampling!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        for f in ("batch_per_task", "hidden_dim", "actor_update_freq", "critic_target_update_freq"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be >= 1")
