"""CARE hyperparameters: multi-task SAC's plus the context encoder and the mixture of encoders."""

from __future__ import annotations

from dataclasses import dataclass

from agents.care.context import ContextConfig
from agents.care.manual import MAPPINGS
from agents.sac.parts import LOSSES

ATTENTIONS = ("dot", "mlp", "manual")
ACTOR_ATTENTIONS = ("shared", "untrained")
TARGET_CONTEXTS = ("copy", "online")


@dataclass(frozen=True)
class CAREConfig(ContextConfig):
    """CARE (Sodhani, Zhang & Pineau 2021, Algorithm 1 and appendix table 8) on top of multi-task SAC.

    Where the paper and the authors' released code differ, the switch defaults to the paper; the
    ``care-mtrl-*`` presets select the released code's choice for every switch (docs/fidelity.md).
    """

    name: str = "care"
    n_experts: int = 6
    """Number k of state encoders (paper: 6 for MT10, 10 for MT50; see :meth:`for_suite`)."""
    encoder_hidden: int = 50
    """Hidden units of each state encoder (ref: 50)."""
    encoder_layers: int = 1
    """Hidden layers of each state encoder (1 hidden layer = two linear layers) (ref: two layers)."""
    encoder_dim: int = 50
    """Output size of each state encoder, z_enc^j (ref: 50; must equal context_dim for dot attention)."""
    mixture_mlp: bool = True
    """Pass the attention-weighted sum through a two-layer MLP (paper, Algorithm 1 line 6:
    z_enc = MLP(sum_j alpha_j z_enc^j)); False feeds the weighted sum directly."""
    attention: str = "dot"
    """``"dot"``: alpha = softmax_j(z_enc^j . stopgrad(z_context)), state dependent (paper);
    ``"mlp"``: alpha = softmax(MLP(z_context)), a k-way logit head on the context only (ref);
    ``"manual"``: alpha fixed by a hand-made map of tasks to encoders (``manual_mapping``), uniform over
    each task's listed encoders (the paper's "Manually mapping tasks to encoders" ablation)."""
    manual_mapping: str | None = None
    """With ``attention="manual"``: the map's name in ``agents.care.manual.MAPPINGS`` (``"mt10"``: the
    paper's table, 9 encoders; ``"toy"``: bcmdp's, 7 encoders)."""
    attention_layers: int = 1
    """Hidden layers (of ``context_hidden`` units) of the ``"mlp"`` attention head (bcmdp: 1; the released
    code: 2, i.e. 50 -> 50 -> 50 -> k)."""
    top_k: int | None = None
    """``None``: soft attention over all k encoders (paper's CARE). An int: keep only the top_k largest
    weights and renormalise them to sum to 1 (the paper's hard-attention ablation)."""
    detach_attention_input: bool = True
    """Stop the gradient from the attention into the context encoder (paper: z_context is detached
    before the attention). z_context is then trained only through its concatenation into z. The released
    config asks for it under the key ``should_detach_task-encoding``, which its code never reads (it
    reads ``should_detach_task_encoding``), so the released runs did not detach: ``care-mtrl-*`` set False."""
    context_losses: tuple[str, ...] = ("actor", "critic")
    """Losses whose gradient trains the context encoder (paper, Algorithm 3: J_Q + J_pi; ref:
    ("critic",), the actor reads a detached encoder). Applies when encoders are shared."""
    encoder_losses: tuple[str, ...] = ("actor", "critic")
    """Losses whose gradient trains the k state encoders, the attention and the mixture MLP (paper,
    Algorithm 4: J_Q + J_pi; ref: ("critic",)). Applies when encoders are shared."""
    share_encoders: bool = True
    """One encoder stack (context encoder + mixture) read by actor and critic (paper and ref). False
    gives the actor its own stack, trained by the actor loss only, and the critic its own."""
    actor_attention: str = "shared"
    """Whose attention weights the actor's encoding uses (``attention="mlp"``): ``"shared"``, the one
    attention of the shared encoder, trained with it (bcmdp); ``"untrained"``, an attention MLP of the
    actor's own, initialised like the rest and trained by no loss, over the shared experts and context
    encoding, all read without gradient (the released code: the actor's mixture encoder has its own
    ``AttentionBasedExperts``, only its experts are tied to the critic's, and the actor's optimiser gets
    ``actor.model``'s parameters alone; docs/fidelity.md, row 14)."""
    target_context: str = "copy"
    """What the target encoder (the critic target's encoding of the next observation) reads the context
    through: ``"copy"``, its own Polyak copy of the context encoder (bcmdp); ``"online"``, the online
    context encoder, with the experts, attention and mixture still target copies (the released code: the
    task encoder has no target copy; docs/fidelity.md, row 15)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.attention not in ATTENTIONS:
            raise ValueError(f"attention must be one of {ATTENTIONS}, got {self.attention!r}")
        if (self.attention == "manual") != (self.manual_mapping is not None):
            raise ValueError("attention='manual' and manual_mapping go together (one without the other)")
        if self.manual_mapping is not None:
            if self.manual_mapping not in MAPPINGS:
                raise ValueError(
                    f"manual_mapping must be one of {sorted(MAPPINGS)}, got {self.manual_mapping!r}"
                )
            k = len(MAPPINGS[self.manual_mapping][1])
            if self.n_experts != k or self.top_k is not None:
                raise ValueError(f"manual_mapping={self.manual_mapping!r} needs n_experts={k} and top_k=None")
        if self.attention == "dot" and self.encoder_dim != self.context_dim:
            raise ValueError(
                f"dot attention needs encoder_dim == context_dim, got {self.encoder_dim}, {self.context_dim}"
            )
        if self.top_k is not None and not 1 <= self.top_k <= self.n_experts:
            raise ValueError(f"top_k must be None or in [1, n_experts={self.n_experts}], got {self.top_k}")
        if self.actor_attention not in ACTOR_ATTENTIONS:
            raise ValueError(
                f"actor_attention must be one of {ACTOR_ATTENTIONS}, got {self.actor_attention!r}"
            )
        if self.target_context not in TARGET_CONTEXTS:
            raise ValueError(
                f"target_context must be one of {TARGET_CONTEXTS}, got {self.target_context!r}"
            )
        if self.actor_attention == "untrained":
            if self.attention != "mlp" or not self.share_encoders:
                raise ValueError(
                    "actor_attention='untrained' gives the actor an attention MLP of its own beside shared "
                    "encoders: it needs attention='mlp' and share_encoders=True"
                )
            if "actor" in self.encoder_losses + self.context_losses:
                raise ValueError(
                    "with actor_attention='untrained' the actor reads the shared encoder without gradient; "
                    "set encoder_losses and context_losses to ('critic',)"
                )
        for f in ("context_losses", "encoder_losses"):
            bad = set(getattr(self, f)) - set(LOSSES)
            if bad:
                raise ValueError(f"{f} may hold only {LOSSES}, got {sorted(bad)}")
            if not self.share_encoders and set(getattr(self, f)) != set(LOSSES):
                raise ValueError(
                    f"with share_encoders=False each stack is trained by its own loss; leave {f} at "
                    f"{LOSSES} (it only routes gradients into a shared stack)"
                )

    @classmethod
    def for_suite(cls, n_tasks: int, **changes) -> CAREConfig:
        """The paper's number of experts for a suite (6 up to 10 tasks, MT10; 10 beyond, MT50), unless
        ``changes`` name another."""
        return cls(**{"n_experts": 6 if n_tasks <= 10 else 10, **changes})
