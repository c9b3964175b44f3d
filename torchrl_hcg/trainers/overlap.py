"""Collection overlapped with learning, and collectors on other machines (Ray).

``env.collection`` picks how the training loop (:class:`~torchrl_hcg.trainers.GoalDDPGTrainer`)
gets each cycle's episodes:

* ``sync`` (default): collect the cycle's episodes with the current policy, then train on
  them. The exact loop of baselines HER.
* ``overlap``: while the learner runs cycle ``k``'s gradient steps, the collector (in its
  own processes: TorchRL's :class:`~torchrl.collectors.MultiSyncCollector`, one process per
  ``env.num_workers``) already gathers cycle ``k + 1``'s episodes with the policy of before
  those steps: the network weights are one cycle behind (those after cycle ``k - 1``'s
  updates), the normaliser's statistics are current (they include cycle ``k``'s episodes,
  as in ``sync``). The first cycle of each epoch is collected with the current weights (the
  loop does not collect across an evaluation and checkpoint). Everything else is as in
  ``sync``: whole episodes, every episode stored, normalised and shown to the hooks once,
  exact counters, the same NaN checks.

``env.backend`` picks where the collectors run: ``local`` (this machine's processes) or
``ray``: TorchRL's :class:`~torchrl.collectors.distributed.RayCollector`, ``env.num_workers``
remote collectors (one :class:`~torchrl.collectors.Collector` each, one CPU each) on a Ray
cluster (``env.ray_address``; ``None`` starts a local one), with either collection.

:class:`BackgroundCollection` is the piece that overlaps: it advances a TorchRL collector's
iterator in a thread, so the learner's process only waits on the collector's processes
(or Ray actors) while its own thread trains; weights go to the collector only between two
batches (:meth:`GoalDDPGTrainer.sync_policy`), never while one is being collected.
"""
from __future__ import annotations

import importlib.util
import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

logger = logging.getLogger(__name__)

__all__ = ["BackgroundCollection", "COLLECTIONS", "COLLECTOR_BACKENDS", "has_ray", "ray_init_config"]

#: ``env.collection``: ``sync`` collects, then trains (exact); ``overlap`` collects the next
#: cycle's episodes while the learner trains on this one's (weights one cycle behind)
COLLECTIONS = ("sync", "overlap")
#: ``env.backend``: ``local`` runs the env workers on this machine; ``ray`` runs them as Ray
#: actors (TorchRL's RayCollector) on the cluster at ``env.ray_address``
COLLECTOR_BACKENDS = ("local", "ray")
#: the total number of frames given to a RayCollector that should never stop (its ``-1`` stops at once)
ENDLESS_FRAMES = 2**62


def has_ray() -> bool:
    """Whether ``ray`` is installed (the ``distributed`` extra: ``pip install 'torchrl-hcg[distributed]'``).

    Examples:
        >>> isinstance(has_ray(), bool)
        True
    """
    return importlib.util.find_spec("ray") is not None


def ray_init_config(address: str | None, num_workers: int) -> dict[str, Any]:
    """The ``ray.init`` arguments of a run's :class:`~torchrl.collectors.distributed.RayCollector`:
    with an ``address`` (``"auto"``, ``"host:6379"`` or ``"ray://host:10001"``) it joins that
    cluster; without one it starts a local Ray instance with one CPU per collector and no
    dashboard. An already initialised Ray (``ray.init`` called by the user) is used as it is.

    Examples:
        >>> ray_init_config(None, 2)
        {'num_cpus': 2, 'include_dashboard': False}
        >>> ray_init_config("ray://head:10001", 8)
        {'address': 'ray://head:10001'}
    """
    if address:
        return {"address": str(address)}
    return {"num_cpus": int(num_workers), "include_dashboard": False}


class BackgroundCollection:
    """Advances a collector's iterator in a background thread: :meth:`start` asks for the
    next batch and returns at once, :meth:`wait` blocks until it is there.

    The thread only waits on the collector (its worker processes or Ray actors step the
    envs), so the learner's thread trains meanwhile; one batch at most is in flight. The
    caller sends weights to the collector only while nothing is in flight (a multiprocess
    collector's workers read their shared weights at every step). An exception raised by
    the collector is raised again by :meth:`wait`.

    Examples:
        >>> bg = BackgroundCollection()
        >>> bg.start(iter([1, 2, 3]))
        >>> bg.in_flight
        True
        >>> batch, seconds = bg.wait()
        >>> batch, bg.in_flight, seconds >= 0
        (1, False, True)
    """

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._result: Any = None
        self._error: BaseException | None = None
        self._duration = 0.0

    @property
    def in_flight(self) -> bool:
        """Whether a batch was asked for and not yet taken with :meth:`wait`."""
        return self._thread is not None

    def start(self, iterator: Iterator) -> None:
        """Starts ``next(iterator)`` in a daemon thread.

        Raises:
            RuntimeError: a batch is already in flight.
        """
        if self._thread is not None:
            raise RuntimeError("A batch is already being collected: wait() for it first.")
        self._result, self._error = None, None

        def run() -> None:
            t0 = time.perf_counter()
            try:
                self._result = next(iterator)
            except BaseException as err:  # noqa: BLE001 - raised again in the learner's thread by wait()
                self._error = err
            self._duration = time.perf_counter() - t0

        self._thread = threading.Thread(target=run, name="torchrl_hcg-collection", daemon=True)
        self._thread.start()

    def wait(self) -> tuple[Any, float]:
        """The batch in flight and how long the collector took for it (seconds, from
        :meth:`start`), once it is there.

        Raises:
            RuntimeError: nothing is in flight.
        """
        if self._thread is None:
            raise RuntimeError("No batch is being collected: start() one first.")
        self._thread.join()
        self._thread = None
        result, error, self._result, self._error = self._result, self._error, None, None
        if error is not None:
            raise error
        return result, self._duration
