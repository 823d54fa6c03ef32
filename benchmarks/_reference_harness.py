"""Load the published ModuMorph model code from a user's checkout and pair it with ours.

Only the published ``metamorph/algos/ppo/model.py`` is imported (with what it imports: its own
``transformer.py``, ``utils/model.py`` and its yacs config module, which the repository ships
as ``metamorph/yacs.py``; that needs ``pyyaml`` and ``matplotlib``, both already dependencies
of this project). Nothing of it is copied here: the benchmark reads it from ``--reference-dir``.

Why the care below:

* The published model reads a global config at *forward* time (the batch size, the FA / HN
  switches), so each method keeps a snapshot of its config and :meth:`Reference.activate`
  merges it back into the global object before that method's model runs.
* A comparison is only fair if both sides compute the same function with the same number of
  parameters. :func:`copy_weights` maps every parameter of our model to its published
  counterpart (the published model also builds an embedding and a decoder that ModuMorph's
  hypernetworks replace; they get no gradient and are reported as unused), and the benchmark
  checks that the two give the same log-probabilities and values on the same inputs.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import torch
from torch import Tensor, nn

from modumorph.errors import ModumorphError

# The published README's command-line switches per method (on top of configs/ft.yaml).
README_SWITCHES: dict[str, list[str]] = {
    "metamorph-star": [
        "MODEL.TRANSFORMER.EMBEDDING_DROPOUT",
        "False",
        "MODEL.TRANSFORMER.POS_EMBEDDING",
        "None",
        "PPO.KL_TARGET_COEF",
        "5.",
    ],
    "modumorph": [
        "PPO.KL_TARGET_COEF",
        "5.",
        "MODEL.TRANSFORMER.POS_EMBEDDING",
        "None",
        "MODEL.TRANSFORMER.EMBEDDING_DROPOUT",
        "False",
        "MODEL.TRANSFORMER.FIX_ATTENTION",
        "True",
        "MODEL.TRANSFORMER.HYPERNET",
        "True",
        "MODEL.TRANSFORMER.CONTEXT_ENCODER",
        "linear",
    ],
}
METHODS = tuple(README_SWITCHES)

NUM_TOKENS = 12  # the published trainer hard-codes 12 limb slots and 16 joints
MAX_JOINTS = 16
OBS_DIM = 52
CONTEXT_DIM = 35

# Published parameter name -> ours (first matching rule wins; ``None`` = no counterpart).
_NAME_RULES: list[tuple[str, str | None]] = [
    (r"^mu_net\.", "actor."),
    (r"^v_net\.", "critic."),
]
_INNER_RULES: list[tuple[str, str | None]] = [
    (r"^transformer_encoder\.layers\.(\d+)\.self_attn\.(in_proj_\w+)$", r"encoder.layers.\1.\2"),
    (r"^transformer_encoder\.layers\.(\d+)\.self_attn\.out_proj\.", r"encoder.layers.\1.out_proj."),
    (r"^transformer_encoder\.layers\.(\d+)\.", r"encoder.layers.\1."),
    (r"^limb_embed\.", "embed."),
    (r"^decoder\.", "decoder."),
    (r"^context_embed_attention\.", "fa_context.net.0."),
    (r"^context_encoder_attention\.(\d+)\.", None),  # shifted by one, see _inner_name
    (r"^context_embed_HN\.", "hypernet.context.net.0."),
    (r"^context_encoder_HN\.(\d+)\.", None),  # shifted by one, see _inner_name
    (r"^hnet_embed_weight\.", "hypernet.embed_weight."),
    (r"^hnet_embed_bias\.", "hypernet.embed_bias."),
    (r"^hnet_decoder_weight\.(\d+)\.", r"hypernet.decoder_weight.\1."),
    (r"^hnet_decoder_bias\.(\d+)\.", r"hypernet.decoder_bias.\1."),
]


def _inner_name(name: str) -> str | None:
    # The published context encoders put the first Linear outside a Sequential that starts
    # with a ReLU, so its Linear at index k is our index k + 1.
    for prefix, ours in (
        ("context_encoder_attention.", "fa_context.net."),
        ("context_encoder_HN.", "hypernet.context.net."),
    ):
        if name.startswith(prefix):
            idx, rest = name[len(prefix) :].split(".", 1)
            return f"{ours}{int(idx) + 1}.{rest}"
    for pattern, repl in _INNER_RULES:
        if repl is not None and re.match(pattern, name):
            return re.sub(pattern, repl, name)
    return None


def our_name(published: str) -> str | None:
    """Our parameter name for a published one (``None`` if we have no such parameter)."""
    if published == "log_std":
        return "log_std"
    for pattern, repl in _NAME_RULES:
        if re.match(pattern, published):
            inner = _inner_name(re.sub(pattern, "", published))
            return None if inner is None else repl + inner
    return None


@dataclass
class Reference:
    """The imported published model module, its global config and one snapshot per method."""

    root: Path
    model_module: object
    cfg: object
    snapshots: dict[str, object] = field(default_factory=dict)

    def activate(self, method: str, batch_size: int) -> None:
        """Put ``method``'s config (and the batch size its forward reshapes with) in place."""
        snap = self.snapshots[method]
        self.cfg.merge_from_other_cfg(snap)
        self.cfg.PPO.BATCH_SIZE = int(batch_size)

    def build(self, method: str, batch_size: int, seed: int) -> nn.Module:
        """The published ``ActorCritic`` for ``method`` (ft task, 12 tokens), seeded."""
        if method not in README_SWITCHES:
            raise ModumorphError(
                f"--methods: unknown method {method!r} (valid: {', '.join(METHODS)})"
            )
        cfg = self.cfg
        base = cfg.clone()  # defaults as imported, so methods do not leak into each other
        ft = self.root / "configs" / "ft.yaml"
        if ft.is_file():
            cfg.merge_from_file(str(ft))
        cfg.merge_from_list(README_SWITCHES[method])
        # What the published trainer sets at run time (hard-coded there).
        cfg.MODEL.MAX_LIMBS = NUM_TOKENS
        cfg.MODEL.MAX_JOINTS = MAX_JOINTS
        cfg.PPO.BATCH_SIZE = int(batch_size)
        self.snapshots[method] = cfg.clone()
        space = {
            "proprioceptive": SimpleNamespace(shape=(NUM_TOKENS * OBS_DIM,)),
            "context": SimpleNamespace(shape=(NUM_TOKENS * CONTEXT_DIM,)),
        }
        torch.manual_seed(seed)
        with contextlib.redirect_stdout(io.StringIO()):  # it prints its switches
            model = self.model_module.ActorCritic(space, None)
        cfg.merge_from_other_cfg(base)
        return model


def load_reference(path: str | os.PathLike) -> Reference:
    """Import the published model code from the checkout at ``path`` (one-line errors)."""
    root = Path(path).expanduser().resolve()
    what = f"--reference-dir {path}"
    if not root.is_dir():
        raise ModumorphError(f"{what}: not a directory")
    model_file = root / "metamorph" / "algos" / "ppo" / "model.py"
    if not model_file.is_file():
        raise ModumorphError(
            f"{what}: no metamorph/algos/ppo/model.py (expected a checkout of "
            "github.com/MasterXiong/ModuMorph)"
        )
    loaded = sys.modules.get("metamorph")
    if loaded is not None:
        paths = [Path(p).resolve() for p in getattr(loaded, "__path__", [])]
        if root / "metamorph" not in paths:
            raise ModumorphError(
                f"{what}: another 'metamorph' package is already imported from {paths}"
            )
    os.environ.setdefault("MPLBACKEND", "Agg")  # the model file imports pyplot (unused)
    sys.path.insert(0, str(root))
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            module = importlib.import_module("metamorph.algos.ppo.model")
            config = importlib.import_module("metamorph.config")
    except ImportError as exc:
        raise ModumorphError(f"{what}: importing its model code failed: {exc}") from None
    except Exception as exc:  # a broken checkout: say so in one line
        raise ModumorphError(
            f"{what}: importing its model code failed: {type(exc).__name__}: {exc}"
        ) from None
    for name in ("ActorCritic",):
        if not hasattr(module, name):
            raise ModumorphError(f"{what}: {model_file} has no {name}")
    return Reference(root, module, config.cfg)


def copy_weights(published: nn.Module, ours: nn.Module) -> list[str]:
    """Copy the published model's parameters into ours; return the published ones we lack.

    Every one of our parameters must get exactly one source of the same size (else the name
    map is out of date and the comparison would not be like for like).
    """
    mine = dict(ours.named_parameters())
    filled: set[str] = set()
    unused: list[str] = []
    with torch.no_grad():
        for name, p in published.named_parameters():
            target = our_name(name)
            if target is None or target not in mine:
                unused.append(name)
                continue
            q = mine[target]
            if q.numel() != p.numel():
                raise ModumorphError(
                    f"parameter {name} ({tuple(p.shape)}) does not match our {target} "
                    f"({tuple(q.shape)})"
                )
            q.copy_(p.reshape(q.shape))
            filled.add(target)
    missing = sorted(set(mine) - filled)
    if missing:
        raise ModumorphError(
            f"no published counterpart for our parameter(s) {', '.join(missing[:3])}"
            + (" …" if len(missing) > 3 else "")
        )
    return unused


def reference_obs(obs: dict[str, Tensor]) -> dict[str, Tensor]:
    """Our observation dict in the published layout: flat per-sample vectors, *padding* masks
    (True = absent), 2 action slots per token (token k owns slots 2k, 2k+1) and the
    ``edges`` vector its forward unpacks but never uses."""
    b = obs["proprioceptive"].shape[0]
    return {
        "proprioceptive": obs["proprioceptive"].reshape(b, -1).contiguous(),
        "context": obs["context"].reshape(b, -1).contiguous(),
        "obs_padding_mask": (obs["limb_mask"] == 0).float(),
        "act_padding_mask": (obs["action_mask"] == 0).reshape(b, -1).float(),
        "edges": torch.full((b, 2 * MAX_JOINTS), float(NUM_TOKENS - 1)),
    }


def reference_outputs(
    ref: Reference, model: nn.Module, method: str, obs: dict[str, Tensor], actions: Tensor
) -> tuple[Tensor, Tensor]:
    """Log-probability (B,) and value (B,) of ``actions`` (B, S, 2) from the published model."""
    b = actions.shape[0]
    ref.activate(method, b)
    val, _, logp, _, _, _ = model(obs, act=actions.reshape(b, -1))
    return logp.reshape(b), val.reshape(b)


def perturb_(model: nn.Module, scale: float, seed: int) -> None:
    """Add N(0, scale) to every trainable parameter. The published init sets all hypernetwork
    generator weights to 0 (every robot gets the same generated layers); noise makes the
    equivalence check see robot-dependent weights. Timings do not depend on the values."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(scale * torch.randn(p.shape, generator=g))


def token_counts(robots_dir: str | os.PathLike) -> list[int]:
    """Tokens (torso + limbs) of every robot in a suite folder, from ``metadata/*.json``
    ``num_limbs``: only the padding pattern matters to the timing, and a suite's real token
    counts (Unimal-100 train: 5-11, mean 9.1) differ from the synthetic 3-11 uniform ones."""
    import json

    meta = Path(robots_dir).expanduser() / "metadata"
    files = sorted(meta.glob("*.json")) if meta.is_dir() else []
    if not files:
        raise ModumorphError(f"--robots-dir {robots_dir}: no metadata/*.json files")
    counts = []
    for f in files:
        try:
            n = int(json.loads(f.read_text())["num_limbs"]) + 1
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ModumorphError(f"{f}: no integer 'num_limbs' ({exc})") from None
        if not 1 <= n <= NUM_TOKENS:
            raise ModumorphError(f"{f}: num_limbs + 1 = {n} is outside 1..{NUM_TOKENS}")
        counts.append(n)
    return counts
