"""What a stop or a failure leaves on disk: the state after the last completed update.

:class:`Safekeeping` keeps a host copy of the runner's state after every completed update
and runs the loop under the stop signals (:class:`~.stop.StopSignal`). A stop (Ctrl-C,
SIGTERM, a rank asked to stop) saves that copy and ends the run cleanly; a lost rank saves it
and says how to continue; an input or environment failure (a diverged update, a full disk, a
broken robot) becomes one line naming the iteration and what of the completed work is on
disk; anything else still saves the completed work before its traceback. Never a
half-collected or half-updated state.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.fileio import os_error_text
from modumorph.runs.checkpoint import CheckpointWriteError, host_copy
from modumorph.training.distributed import RankLostError
from modumorph.training.stop import StopSignal
from modumorph.training.update import NonFiniteError


class Safekeeping:
    """The failure handling of ``runner`` (a :class:`~.trainer.Trainer`: its ``run``,
    ``dist``, ``iteration``, ``env_steps`` and ``state_dict()``)."""

    def __init__(self, runner):
        self.runner = runner
        self.saved_iteration: int | None = None  # iteration of the checkpoint on disk
        self.doing = 1  # the iteration under way
        self.latest: dict = {}  # the snapshot after the last completed update
        self._stop = StopSignal()
        self._saved_for_stop = False

    @property
    def stop_requested(self) -> bool:
        return self._stop.requested

    def keep(self) -> None:
        """Take the snapshot of the state after the update just completed."""
        self.latest = self._snapshot()

    def run(self, loop: Callable[[], None]) -> bool:
        """Run ``loop`` under the stop signals; returns whether a stop ended it."""
        runner = self.runner
        # Only rank 0 writes, so only it keeps a full snapshot.
        self.keep()
        self._stop = StopSignal(cooperative=runner.dist.enabled)
        # A collective still waiting some seconds after a stop signal gives up (a lost peer).
        runner.dist.interrupted = self.check_stop
        try:
            with self._stop:
                loop()
        except KeyboardInterrupt:
            self._save(self.latest)
            return True
        except RankLostError as exc:
            path = self._save(self.latest)
            if path is not None:
                raise RankLostError(
                    f"{exc}; the state after iteration {self.latest['iteration']} is saved in "
                    f"{path} (continue with: modumorph train --resume {runner.run.path})"
                ) from None
            raise
        except (ModumorphError, OSError) as exc:
            if isinstance(exc, CheckpointWriteError):
                text = f"cannot write {exc.path} ({exc.reason})"
            else:
                text = str(exc) if isinstance(exc, ModumorphError) else _os_error_line(exc)
            if isinstance(exc, NonFiniteError):
                text += "; the training diverged (lower ppo.lr, check the ppo settings)"
            note = self._after_failure(retry_save=not isinstance(exc, CheckpointWriteError))
            raise ModumorphError(f"iteration {self.doing}: {text}{note}") from None
        except Exception:
            try:  # whatever failed, the completed work is kept
                self._save(self.latest)
            except ModumorphError:
                pass  # the failure itself is what the traceback must show
            raise
        return False

    def check_stop(self) -> bool:
        """Whether a stop signal has arrived. With several ranks the stop waits for the end of
        the iteration, but torchrun kills the ranks 30 s after its SIGTERM (SLURM after its
        ``--signal`` lead time), maybe before that: so on the first look after the signal,
        rank 0 writes the state after the last completed update at once."""
        if self._stop.requested and not self._saved_for_stop:
            self._saved_for_stop = True
            if self.runner.run is not None:
                self.runner.run.save_checkpoint(self.latest)
                self.saved_iteration = self.latest["iteration"]
        return self._stop.requested

    def _after_failure(self, retry_save: bool) -> str:
        """Save the state after the last completed update, if possible; returns what is on
        disk now, as the end of a one-line error ("" on ranks that do not write)."""
        runner = self.runner
        if runner.run is None:
            return ""
        done = self.latest["iteration"]
        resume = f"modumorph train --resume {runner.run.path}"
        if retry_save:
            try:
                path = self._save(self.latest)
                return f"; the state after iteration {done} is saved in {path} (continue with: {resume})"
            except CheckpointWriteError as exc:
                reason = f"; saving the state after iteration {done} failed too ({exc.reason})"
        else:
            runner.iteration, runner.env_steps = done, self.latest["env_steps"]
            reason = ""
        if self.saved_iteration is None:
            return f"{reason}; no checkpoint was written"
        return (
            f"{reason}; the checkpoint of iteration {self.saved_iteration} in {runner.run.path} "
            f"is kept (free space if the disk is full, then continue with: {resume})"
        )

    def _snapshot(self) -> dict:
        """A host copy of the state: saving it after a failure touches no device, so it
        works even when the GPU itself failed or a collective kernel is stuck on it."""
        runner = self.runner
        if runner.run is None:
            return {"iteration": runner.iteration, "env_steps": runner.env_steps}
        return host_copy(runner.state_dict())

    def _save(self, snapshot: dict) -> Path | None:
        runner = self.runner
        runner.iteration, runner.env_steps = snapshot["iteration"], snapshot["env_steps"]
        if runner.run is None:
            return None
        path = runner.run.save_checkpoint(snapshot)
        self.saved_iteration = snapshot["iteration"]
        return path


def _os_error_line(exc: OSError) -> str:
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{os_error_text(exc)}"
