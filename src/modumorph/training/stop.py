"""Stop signals: SIGTERM (SLURM, torchrun) and Ctrl-C become a clean stop of training.

A stop never leaves a half-collected or half-updated state: the trainer saves the state
after the last completed update. How the signal is turned into that stop depends on whether
the run is alone or one rank of several (see :class:`StopSignal`).
"""

from __future__ import annotations

import signal


class StopSignal:
    """Turns SIGTERM into the same clean stop as Ctrl-C.

    Alone, a signal stops the run at once (the last completed update is saved). With
    several ranks (``cooperative``) a first SIGINT or SIGTERM only raises ``requested``; the
    ranks agree on it at the end of the iteration and all stop there together, so no rank
    is left waiting in a collective. A second signal stops at once.
    """

    def __init__(self, cooperative: bool = False):
        self.requested = False
        self.cooperative = cooperative
        self._old: dict = {}

    def __enter__(self):
        def handler(signum, frame):
            if self.cooperative and not self.requested:
                self.requested = True
                return
            self.requested = True
            raise KeyboardInterrupt

        signals = (signal.SIGTERM, signal.SIGINT) if self.cooperative else (signal.SIGTERM,)
        try:
            for sig in signals:
                self._old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            self._old = {}
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
