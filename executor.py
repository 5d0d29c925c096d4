"""Chunk execution: one (B, 7) action per control step from predicted (B, T, 7) action chunks.

:class:`ChunkExecutor` drives B episodes at once over any ``predict_chunks(observations) -> (B', T, 7)``
callable (a model in this process, a policy server, a script). It is the one implementation behind
:class:`spatialvla.policy.SpatialVLAPolicy`, ``spatialvla.sim.policies.ModelBatchPolicy`` and
``spatialvla.serve.client.RemotePolicy`` (docs/DESIGN.md section 10):

- ``chunk``: execute the whole chunk, then predict again (one call per T steps);
- ``receding``: execute the first ``k < T`` actions, then predict again (receding horizon);
- ``ensemble``: predict every step; execute the weighted mean of the last T chunks' actions for the
  current step, the chunk predicted ``a`` steps ago weighing ``exp(-decay * a)`` (SimplerEnv's temporal
  ensembling with decay 0.8: the newest chunk weighs most); the gripper of the mean is binarised again
  (``>= GRIPPER_OPEN_THRESHOLD`` -> 1);
- ``sticky_gripper=n``: once the commanded gripper changes, the new value is held for ``n`` steps;
- ``prefetch`` (``chunk`` only): once only ``prefetch_at`` actions are left, the next chunk is asked for on a
  background thread from the current observation while the queued actions keep executing. A chunk
  predicted from the observation of step r holds the actions of steps r .. r+T-1, so with ``skip_elapsed``
  the actions of steps that passed while it was on its way are dropped.

One call of ``predict_chunks`` serves every episode that needs a chunk at a step; the state of the B
episodes is held in arrays and updated with vectorised numpy (no loop over episodes). Episodes may end at
different steps (their observation is None: not stepped) and be reset one by one (:meth:`reset_envs`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from .conventions import ACTION_DIM, GRIPPER_INDEX, GRIPPER_OPEN_THRESHOLD

__all__ = [
    "EXECUTIONS",
    "ChunkExecutor",
    "check_decay",
    "default_execution",
    "ensemble_actions",
    "ensemble_current",
]

#: chunk execution strategies (module docstring)
EXECUTIONS = ("chunk", "receding", "ensemble")

PredictChunks = Callable[[Sequence[Any]], Any]


def check_decay(decay: Any, name: str = "ensemble_decay") -> float:
    """A finite real number >= 0 (bools, strings, NaN, inf and negatives raise naming ``name``)."""
    if isinstance(decay, bool) or not isinstance(decay, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number >= 0 (or None for the chunk queue), got {decay!r}")
    if not math.isfinite(float(decay)) or decay < 0:
        raise ValueError(
            f"{name} must be a finite number >= 0 (newest chunk weighs most; SimplerEnv used 0.8), got {decay}"
        )
    return float(decay)


def default_execution(execution: str | None, ensemble_decay: float | None) -> tuple[str, float]:
    """The front ends' shorthand (``SpatialVLAPolicy``, ``RemotePolicy``): no ``execution`` means temporal
    ensembling when an ``ensemble_decay`` is given, else chunk execution; the decay defaults to 0.8."""
    if execution is None:
        execution = "chunk" if ensemble_decay is None else "ensemble"
    return execution, 0.8 if ensemble_decay is None else ensemble_decay


def _binarise_gripper(actions: np.ndarray, gripper_dim: int | None) -> None:
    """In place: the gripper column of ``actions`` (..., 7) -> 1.0 (open) / 0.0 (closed)."""
    if gripper_dim is not None:
        actions[..., gripper_dim] = (actions[..., gripper_dim] >= GRIPPER_OPEN_THRESHOLD).astype(np.float64)


def ensemble_actions(
    predictions: Sequence[np.ndarray], decay: float, gripper_dim: int | None = GRIPPER_INDEX
) -> np.ndarray:
    """Weighted mean of one episode's predictions for the current step.

    Args:
        predictions: K actions (7,) for the current step, oldest first: ``predictions[-1]`` is from the chunk
            predicted now (age 0), ``predictions[-1 - k]`` from the chunk predicted k steps ago.
        decay: a >= 0; the weight of age k is ``exp(-a k)``, normalised.
        gripper_dim: index of the 0/1 gripper, binarised after averaging (None: no binarisation).

    Returns:
        (7,) float64 action.
    """
    decay = check_decay(decay, "ensemble decay")
    if not len(predictions):
        raise ValueError("ensemble_actions needs at least one prediction")
    stacked = np.stack([np.asarray(p, np.float64) for p in predictions])  # (K, 7), oldest first
    return ensemble_current(stacked[None], decay, gripper_dim)[0]


def ensemble_current(
    current: np.ndarray, decay: float, gripper_dim: int | None = GRIPPER_INDEX
) -> np.ndarray:
    """Weighted means of G episodes' K predictions each for the current step.

    Args:
        current: (G, K, 7) float64 actions for the current step, oldest first along K (age K-1 .. 0).
        decay: a >= 0 (checked by the caller); the weight of age k is ``exp(-a k)``, normalised.
        gripper_dim: index of the 0/1 gripper, binarised after averaging (None: no binarisation).

    Returns:
        (G, 7) float64 actions.
    """
    if not np.isfinite(current).all():
        raise ValueError(f"ensemble_actions got non-finite predictions: {current.tolist()}")
    k = current.shape[1]
    weights = np.exp(-decay * np.arange(k - 1, -1, -1, dtype=np.float64))  # (K,), oldest first
    actions = (weights[None, :, None] * current).sum(1) / weights.sum()
    _binarise_gripper(actions, gripper_dim)
    return actions


def _replan_every(execution: str, chunk_size: int, replan_every: int | None) -> int:
    """Actions executed per chunk: T for ``chunk``, 1 for ``ensemble``, k (default T // 2) for ``receding``."""
    if execution not in EXECUTIONS:
        raise ValueError(f"execution must be one of {EXECUTIONS}, got {execution!r}")
    if execution == "chunk":
        return chunk_size
    if execution == "ensemble":
        return 1
    k = max(1, chunk_size // 2) if replan_every is None else replan_every
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= int(k) <= chunk_size:
        raise ValueError(f"replan_every must be in [1, {chunk_size}] (the chunk size), got {k!r}")
    return int(k)


def _non_negative_steps(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be >= 0 steps (an integer), got {value!r}")
    return int(value)


class ChunkExecutor:
    """Chunk queue / receding horizon / temporal ensembling / sticky gripper / prefetch for B episodes.

    Args:
        predict_chunks: ``predict_chunks(observations) -> (B', T, 7)`` actions for a list of B' observations
            (any objects; passed through unchanged). Called once per step with the episodes that need a chunk.
        chunk_size: T, the steps per predicted chunk.
        execution: ``chunk`` | ``receding`` | ``ensemble`` (module docstring).
        replan_every: with ``receding``: actions executed per chunk (1 <= k <= T; default T // 2).
        ensemble_decay: with ``ensemble``: the decay a >= 0 (checked in every mode).
        sticky_gripper: hold a gripper change for this many steps (0: off).
        prefetch: ask for the next chunk on a background thread (``chunk`` only).
        prefetch_at: with ``prefetch``: queued actions left when the next chunk is asked for (0 <= n < T).
        skip_elapsed: with ``prefetch``: drop the actions of steps that passed while the chunk was on its way.
        num_envs: B, the episodes driven in lockstep (``reset`` changes it).

    Attributes:
        num_calls / batch_sizes: calls of ``predict_chunks`` and their batch sizes.
        stalls: times a step waited for a prefetched chunk still on its way.
        wait_s: seconds the steps spent waiting for chunks.
        last_origin: (B, 2) int, ``(r, i)``: the last executed action of episode b is entry i of the chunk
            predicted from the observation of its step r (-1: none yet).
    """

    def __init__(
        self,
        predict_chunks: PredictChunks,
        chunk_size: int,
        *,
        execution: str = "chunk",
        replan_every: int | None = None,
        ensemble_decay: float = 0.8,
        sticky_gripper: int = 0,
        prefetch: bool = False,
        prefetch_at: int = 1,
        skip_elapsed: bool = True,
        num_envs: int = 1,
    ) -> None:
        if not callable(predict_chunks):
            raise TypeError(f"predict_chunks must be callable, got {type(predict_chunks).__name__}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
        self.predict_chunks = predict_chunks
        self.chunk_size = int(chunk_size)
        self.execution = execution
        self.replan_every = _replan_every(execution, self.chunk_size, replan_every)
        self.ensemble_decay = check_decay(ensemble_decay, "ensemble_decay")
        self.sticky_gripper = _non_negative_steps("sticky_gripper", sticky_gripper)
        self.prefetch = bool(prefetch)
        if self.prefetch and execution != "chunk":
            raise ValueError(
                f"prefetch=True works with the chunk queue only (execution='chunk'), got execution={execution!r}"
            )
        if self.prefetch and not 0 <= int(prefetch_at) < self.chunk_size:
            raise ValueError(
                f"prefetch_at must be in [0, {self.chunk_size - 1}] (chunk size - 1), got {prefetch_at}"
            )
        self.prefetch_at, self.skip_elapsed = int(prefetch_at), bool(skip_elapsed)
        self._pool = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="spatialvla-prefetch")
            if self.prefetch
            else None
        )
        self._lock = threading.Lock()
        self._futures: dict[int, tuple[Future, np.ndarray, np.ndarray]] = {}
        self._next_future_id = 0
        self.num_calls = 0
        self.batch_sizes: list[int] = []
        self.stalls = 0
        self.wait_s = 0.0
        self.reset(num_envs)

    # ------------------------------------------------------------------ state
    def reset(self, num_envs: int | None = None) -> None:
        """Start new episodes in every slot (``num_envs``: their number B, default unchanged)."""
        self._cancel_pending()
        b = int(self.num_envs if num_envs is None else num_envs)
        if b < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = b
        t = self.chunk_size
        self._plan = np.zeros((b, t, ACTION_DIM))  # chunk / receding: the chunk being executed
        self._plan_origin = np.zeros(b, np.int64)  # step of the observation it was predicted from
        self._next = np.zeros(b, np.int64)  # its next entry to execute
        self._end = np.zeros(b, np.int64)  # one past its last entry to execute (next >= end: empty)
        self._recent = np.zeros((b, t, t, ACTION_DIM))  # ensemble: the last T chunks, oldest first
        self._held = np.zeros(b, np.int64)  # ensemble: chunks held (<= T)
        self._steps = np.zeros(b, np.int64)  # steps executed in the episode
        self._grip_hold = np.zeros(b, np.int64)  # sticky gripper: steps the held value stays
        self._grip_value = np.zeros(b)  # sticky gripper: the last executed gripper value
        self._grip_known = np.zeros(b, bool)  # sticky gripper: a value was executed already
        self._pending = np.full(b, -1, np.int64)  # prefetch: id of the request on its way (-1: none)
        self._ready = np.zeros(b, bool)  # prefetch: a prefetched chunk is waiting
        self._ready_chunk = np.zeros((b, t, ACTION_DIM))
        self._ready_origin = np.zeros(b, np.int64)
        self.last_origin = np.full((b, 2), -1, np.int64)

    def reset_envs(self, env_ids: Sequence[int] | np.ndarray) -> None:
        """Start a new episode in the slots ``env_ids`` only (the others go on)."""
        ids = np.asarray(env_ids, np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise IndexError(f"env_ids must be in [0, {self.num_envs - 1}], got {ids.tolist()}")
        for name in ("_plan_origin", "_next", "_end", "_held", "_steps", "_grip_hold", "_ready_origin"):
            getattr(self, name)[ids] = 0
        self._grip_known[ids] = False
        self._ready[ids] = False
        self._pending[ids] = -1  # a request on its way for them is not used
        self.last_origin[ids] = -1

    def queued(self, env: int = 0) -> np.ndarray:
        """(n, 7): the actions of episode ``env`` still queued from its current chunk (chunk / receding)."""
        return self._plan[env, self._next[env] : self._end[env]].copy()

    def _cancel_pending(self) -> None:
        """Cancel or wait out every request on its way (the episodes it was for are over)."""
        for future, _, _ in self._futures.values():
            future.cancel()
            try:
                future.result()
            except Exception:  # noqa: BLE001 - the episode it was for is over
                pass
        self._futures.clear()

    def close(self) -> None:
        """Finish pending requests and stop the prefetch thread."""
        self._cancel_pending()
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    # ------------------------------------------------------------------ predicting
    def _predict(self, observations: list) -> np.ndarray:
        """One ``predict_chunks`` call: (B', T, 7) float64, the shape checked."""
        chunks = np.asarray(self.predict_chunks(observations), np.float64)
        want = (len(observations), self.chunk_size, ACTION_DIM)
        if chunks.shape != want:
            raise ValueError(
                f"predict_chunks returned shape {chunks.shape} for {len(observations)} observation(s); "
                f"expected {want} (observations, chunk size, action dims)"
            )
        with self._lock:
            self.num_calls += 1
            self.batch_sizes.append(len(observations))
        return chunks

    def _resolve(self, ids: np.ndarray) -> None:
        """Wait for the prefetched requests of episodes ``ids``; store their chunks as ready."""
        for fid in np.unique(self._pending[ids]):
            if fid < 0:
                continue
            future, envs, origins = self._futures.pop(int(fid))
            mine = self._pending[envs] == fid  # still waiting for this request (not reset since)
            self._pending[envs[mine]] = -1  # also when it failed: the next step asks afresh
            if not future.done():
                self.stalls += 1
            chunks = future.result()
            envs, origins, chunks = envs[mine], origins[mine], chunks[mine]
            self._ready[envs] = True
            self._ready_chunk[envs] = chunks
            self._ready_origin[envs] = origins

    def _install_ready(self, ids: np.ndarray) -> np.ndarray:
        """Start the prefetched chunks of ``ids`` at the current step; returns the ids still needing one."""
        self._resolve(ids)
        ready = ids[self._ready[ids]]
        self._ready[ready] = False
        origin = self._ready_origin[ready]
        skip = self._steps[ready] - origin if self.skip_elapsed else np.zeros(len(ready), np.int64)
        usable = skip < self.chunk_size
        use = ready[usable]
        self._plan[use] = self._ready_chunk[use]
        self._plan_origin[use] = origin[usable]
        self._next[use] = skip[usable]
        self._end[use] = self.chunk_size
        return np.setdiff1d(ids, use)

    def _plan_fresh(self, ids: np.ndarray, observations: list) -> None:
        """Predict chunks for ``ids`` from this step's observations and start executing them."""
        chunks = self._predict([observations[i] for i in ids])
        if self.execution == "ensemble":
            self._recent[ids, :-1] = self._recent[ids, 1:]
            self._recent[ids, -1] = chunks
            self._held[ids] = np.minimum(self._held[ids] + 1, self.chunk_size)
        else:
            self._plan[ids] = chunks
            self._plan_origin[ids] = self._steps[ids]
            self._next[ids] = 0
            self._end[ids] = self.replan_every

    def _prefetch(self, active: np.ndarray, observations: list) -> None:
        """Ask for the next chunks of the episodes with at most ``prefetch_at`` queued actions."""
        left = self._end[active] - self._next[active]
        ids = active[(left <= self.prefetch_at) & (self._pending[active] < 0) & ~self._ready[active]]
        if not ids.size:
            return
        fid = self._next_future_id
        self._next_future_id += 1
        future = self._pool.submit(self._predict, [observations[i] for i in ids])
        self._futures[fid] = (future, ids, self._steps[ids].copy())
        self._pending[ids] = fid

    # ------------------------------------------------------------------ acting
    def act(self, observations: Sequence[Any]) -> np.ndarray:
        """The actions to execute now: (B, 7) float64; row b is NaN where ``observations[b]`` is None (an
        episode that ended: not stepped)."""
        observations = list(observations)
        if len(observations) != self.num_envs:
            raise ValueError(
                f"got {len(observations)} observations for {self.num_envs} episodes; call reset({len(observations)})"
            )
        active = np.flatnonzero([o is not None for o in observations])
        out = np.full((self.num_envs, ACTION_DIM), np.nan)
        if not active.size:
            return out
        need = active if self.execution == "ensemble" else active[self._next[active] >= self._end[active]]
        if need.size:
            t0 = time.perf_counter()
            if self.prefetch:
                need = self._install_ready(need)
            if need.size:
                self._plan_fresh(need, observations)
            self.wait_s += time.perf_counter() - t0
        out[active] = self._ensembled(active) if self.execution == "ensemble" else self._pop(active)
        if self.sticky_gripper > 0:
            out[active] = self._sticky(active, out[active])
        if self.prefetch:
            self._prefetch(active, observations)
        self._steps[active] += 1
        return out

    def _pop(self, ids: np.ndarray) -> np.ndarray:
        """The next queued action of each episode in ``ids``: (len(ids), 7)."""
        idx = self._next[ids]
        actions = self._plan[ids, idx]
        self.last_origin[ids, 0] = self._plan_origin[ids]
        self.last_origin[ids, 1] = idx
        self._next[ids] = idx + 1
        return actions

    def _ensembled(self, ids: np.ndarray) -> np.ndarray:
        """Temporal ensembles of the episodes in ``ids``: (len(ids), 7).

        The chunk at position p of ``_recent`` (oldest first) was predicted ``T-1-p`` steps ago, so its
        entry ``T-1-p`` is its action for this step; episodes holding n chunks use positions T-n .. T-1.
        Episodes with the same n share one vectorised mean (at most T groups)."""
        t = self.chunk_size
        positions = np.arange(t)
        current = self._recent[ids][:, positions, t - 1 - positions]  # (G, T, 7), oldest first
        held = self._held[ids]
        actions = np.empty((len(ids), ACTION_DIM))
        for n in np.unique(held):
            rows = held == n
            actions[rows] = ensemble_current(current[rows, t - n :], self.ensemble_decay)
        self.last_origin[ids, 0] = self._steps[ids]
        self.last_origin[ids, 1] = 0
        return actions

    def _sticky(self, ids: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Sticky gripper for the episodes in ``ids``: a change of the gripper is held for n steps."""
        g = GRIPPER_INDEX
        actions = actions.copy()
        holding = self._grip_hold[ids] > 0
        actions[holding, g] = self._grip_value[ids[holding]]
        self._grip_hold[ids[holding]] -= 1
        changed = ~holding & self._grip_known[ids] & (actions[:, g] != self._grip_value[ids])
        self._grip_hold[ids[changed]] = self.sticky_gripper - 1
        self._grip_value[ids] = actions[:, g]
        self._grip_known[ids] = True
        return actions

    def sticky(self, env: int, action: np.ndarray) -> np.ndarray:
        """The sticky-gripper rule applied to one action (7,) of episode ``env`` (updates its state)."""
        return self._sticky(np.array([int(env)]), np.asarray(action, np.float64)[None])[0]
