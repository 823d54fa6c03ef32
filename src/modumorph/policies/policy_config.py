"""Typed, frozen configuration of the controllers.

One :class:`PolicyConfig` describes one actor-critic completely (both networks share it; they
differ only in their output width). It is passed explicitly to the modules that need it: there
is no global config, and the batch size is always read from the tensors (the published code reads
it from its global config inside ``forward``, which breaks any other batch size).

Defaults are the paper/reference values for MetaMorph* on flat terrain; the named presets in
:mod:`modumorph.policies.presets` switch the method-specific flags on.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

from modumorph.envs.tasks import HEIGHT_MAP_DIM  # re-exported: the height-map branch's input
from modumorph.errors import ConfigError
from modumorph.robots.features import CONTEXT_DIM, DEFAULT_NUM_TOKENS, JOINT_SLOTS, PROPRIO_DIM

Architecture = Literal["transformer", "mlp"]


@dataclass(frozen=True)
class HeightMapConfig:
    """The exteroceptive branch for tasks ``vt`` and ``obstacles`` (encoded before the decoder,
    as in the published code).

    An MLP with a ReLU after *every* layer (the reference keeps the final one), whose output is
    tiled over the limb tokens and concatenated before the decoder ("late" fusion).
    """

    input_dim: int = HEIGHT_MAP_DIM
    hidden_dims: tuple[int, ...] = (64, 64)

    def __post_init__(self) -> None:
        if self.input_dim < 1 or not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ConfigError(
                f"height_map: input_dim and hidden_dims must be positive and non-empty, "
                f"got {self.input_dim} and {self.hidden_dims}"
            )

    @property
    def out_dim(self) -> int:
        return self.hidden_dims[-1]


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes the shape and initialisation of an actor-critic.

    Sizes follow the published code and paper Appendix A. The node-wise switches are the
    paper's proof-of-concept variants (Sec. 3.1.1): separate parameters per (robot, limb slot),
    looked up by ``robot_ids``; they need ``num_robots``.
    """

    method: str = "metamorph-star"
    architecture: Architecture = "transformer"
    num_tokens: int = DEFAULT_NUM_TOKENS
    obs_dim: int = PROPRIO_DIM
    context_dim: int = CONTEXT_DIM
    slots_per_token: int = JOINT_SLOTS
    # Base transformer.
    d_model: int = 128
    num_layers: int = 5
    num_heads: int = 2
    ff_dim: int = 1024
    embed_scale: bool = True
    pos_embedding: bool = False
    embed_dropout: float = 0.0
    decoder_dims: tuple[int, ...] = ()
    height_map: HeightMapConfig | None = None
    embed_init: float = 0.1
    decoder_init: float = 0.01
    # Modulation.
    fixed_attention: bool = False
    fa_context_dims: tuple[int, ...] = (128, 128, 128)
    hypernet_embed: bool = False
    hypernet_decoder: bool = False
    hn_context_dims: tuple[int, ...] = (128, 128)
    node_wise_embed: bool = False
    node_wise_decoder: bool = False
    num_robots: int = 0
    per_robot_cache: bool = True
    # MLP baseline.
    mlp_hidden_dims: tuple[int, ...] = (256, 256, 256)
    # Gaussian head.
    action_std: float = 0.9
    learn_std: bool = False

    def __post_init__(self) -> None:
        def fail(msg: str) -> None:
            raise ConfigError(f"policy config ({self.method}): {msg}")

        if self.architecture not in ("transformer", "mlp"):
            fail(f"architecture must be 'transformer' or 'mlp', got {self.architecture!r}")
        for name in (
            "num_tokens",
            "obs_dim",
            "context_dim",
            "slots_per_token",
            "d_model",
            "num_layers",
            "num_heads",
            "ff_dim",
        ):
            if getattr(self, name) < 1:
                fail(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.num_heads:
            fail(f"d_model {self.d_model} is not divisible by num_heads {self.num_heads}")
        if not 0.0 <= self.embed_dropout < 1.0:
            fail(f"embed_dropout must be in [0, 1), got {self.embed_dropout}")
        if self.action_std <= 0:
            fail(f"action_std must be > 0, got {self.action_std}")
        for name in ("decoder_dims", "fa_context_dims", "hn_context_dims", "mlp_hidden_dims"):
            dims = getattr(self, name)
            if not isinstance(dims, tuple) or any(int(v) < 1 for v in dims):
                fail(f"{name} must be a tuple of positive ints, got {dims!r}")
        if self.fixed_attention and (
            not self.fa_context_dims or self.fa_context_dims[-1] != self.d_model
        ):
            fail(
                f"fixed attention needs fa_context_dims ending in d_model={self.d_model} "
                f"(the context embedding is projected to query and key), got "
                f"{self.fa_context_dims}"
            )
        if self.hypernet and not self.hn_context_dims:
            fail("hypernetwork needs at least one hn_context_dims entry")
        if self.hypernet_embed and self.node_wise_embed:
            fail("hypernet_embed and node_wise_embed both replace the embedding; pick one")
        if self.hypernet_decoder and self.node_wise_decoder:
            fail("hypernet_decoder and node_wise_decoder both replace the decoder; pick one")
        if self.node_wise and self.num_robots < 1:
            fail("node-wise parameters need num_robots >= 1 (one parameter set per robot index)")
        if self.architecture == "mlp" and (
            self.fixed_attention or self.hypernet or self.node_wise or self.pos_embedding
        ):
            fail("the MLP baseline takes no fixed attention, hypernetwork, node-wise or PE option")
        if self.architecture == "mlp" and not self.mlp_hidden_dims:
            fail("the MLP baseline needs at least one hidden layer")

    @property
    def hypernet(self) -> bool:
        return self.hypernet_embed or self.hypernet_decoder

    @property
    def node_wise(self) -> bool:
        return self.node_wise_embed or self.node_wise_decoder

    @property
    def needs_context(self) -> bool:
        """Whether the networks read ``obs['context']``."""
        return self.fixed_attention or self.hypernet

    @property
    def per_robot(self) -> bool:
        """Whether some computation depends on the robot alone (and can be cached per robot)."""
        return self.fixed_attention or self.hypernet or self.node_wise


def config_field_names() -> list[str]:
    return [f.name for f in fields(PolicyConfig)]
