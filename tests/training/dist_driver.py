"""One rank of a distributed test run: ``modumorph train`` plus the hooks the tests need.

Run under ``torchrun`` or with RANK / WORLD_SIZE / MASTER_ADDR / MASTER_PORT set, as
``python dist_driver.py MODE OUT_DIR [train arguments...]``. MODE:

* ``dump``: after training, write this rank's parameters, statistics and shard to
  ``OUT_DIR/rank{R}.pt``;
* ``first``: write the first update's raw batch, parameters before and after and the lr;
* ``die:K``: rank 1 exits abruptly when iteration K starts;
* ``stall:K``: rank 1 stops responding (sleeps) when iteration K starts.

Everything else is the library's real code path (``modumorph.commands.main``).
"""

from __future__ import annotations

import os
import sys
import time

import torch

from modumorph.commands import main as cli_main
from modumorph.training import ppo as ppo_mod
from modumorph.training import trainer as trainer_mod


def _params(module) -> dict[str, torch.Tensor]:
    """The weights (the normaliser's statistics, also in the state dict, are dumped apart)."""
    return {
        k: v.detach().cpu().clone()
        for k, v in module.state_dict().items()
        if not k.startswith("obs_norm.")
    }


def _install(mode: str, out: str, rank: int) -> None:
    Trainer = trainer_mod.Trainer
    if mode == "dump":
        real_train = Trainer.train

        def train_and_dump(self):
            result = real_train(self)
            torch.save(
                {
                    "params": _params(self.policy),
                    "obs_norm": {
                        k: torch.from_numpy(v)
                        for k, v in self.policy.obs_norm.rms.state_dict().items()
                    },
                    "reward": {
                        k: torch.as_tensor(v)
                        for k, v in self.alg.reward_scaler.rms.state_dict().items()
                    },
                    "shard": [self.suite.names[i] for i in self.collector.shard],
                    "probabilities": torch.from_numpy(self.envs.sampler.probabilities()),
                    "iteration": self.iteration,
                    "layout": [
                        self.dist.rank,
                        self.dist.world_size,
                        self.dist.local_rank,
                        self.dist.local_world_size,
                        torch.get_num_threads(),
                    ],
                },
                f"{out}/rank{rank}.pt",
            )
            return result

        Trainer.train = train_and_dump
    elif mode == "first":
        real_norm = ppo_mod.PPO.normalise_advantages

        def capture(self, batch):
            flat = {k: v for k, v in batch.items() if k != "obs"}
            torch.save(
                {
                    "batch": {
                        **{k: v.clone() for k, v in flat.items()},
                        **{f"obs.{k}": v.clone() for k, v in batch["obs"].items()},
                    },  # fmt: skip
                    "before": _params(self.policy),
                    "lr": self.optimizer.param_groups[0]["lr"],
                },
                f"{out}/batch{rank}.pt",
            )
            real_norm(self, batch)

        real_log = Trainer.log

        def first_only(self, *args):
            logged = real_log(self, *args)  # after the update of the iteration just counted
            if self.iteration == 1:
                torch.save({"after": _params(self.policy)}, f"{out}/after{rank}.pt")
            return logged

        ppo_mod.PPO.normalise_advantages = capture
        Trainer.log = first_only
    elif mode.startswith(("die:", "stall:")):
        kind, at = mode.split(":")
        real_collect = Trainer.collect

        def faulty(self, obs, robot_ids):  # at the start of iteration ``at`` + 1
            if rank == 1 and self.iteration == int(at):
                if kind == "die":
                    os._exit(17)
                time.sleep(3600)
            return real_collect(self, obs, robot_ids)

        Trainer.collect = faulty
    else:
        raise SystemExit(f"unknown mode {mode!r}")


if __name__ == "__main__":
    _install(sys.argv[1], sys.argv[2], int(os.environ.get("RANK", "0")))
    sys.exit(cli_main(sys.argv[3:]))
