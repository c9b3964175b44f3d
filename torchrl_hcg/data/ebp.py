"""Energy-Based Prioritization (Zhao & Tresp, 2018) as a HER-style TorchRL sampler.

EBP ranks whole episodes by the physical work done on the manipulated object: the
trajectory energy is computed from the object's achieved goal (position, plus the
orientation for Hand tasks) once, when the episode is stored, and episodes are then
drawn with probability ``p ∝ E^(1 / (temperature + 0.01))``. Inside a drawn episode the
time step is uniform and the goal is relabelled exactly as HER ``future`` does.
"""
from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import NestedKey
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from torchrl_hcg.data.her import HERSampler, _episode_shape, read_storage

try:  # TorchRL's compiled segment trees (the ones PrioritizedSampler uses)
    from torchrl._torchrl import SumSegmentTreeFp64 as _SumTree
except ImportError:  # pragma: no cover - depends on the installed torchrl build
    _SumTree = None

logger = logging.getLogger(__name__)

EnergyFn = Callable[[torch.Tensor], torch.Tensor]

#: families with an EBP energy definition: goal = object position (fetch) or
#: position + quaternion ``(w, x, y, z)`` (hand)
ENERGY_FAMILIES = ("fetch", "hand")
#: families whose goal is not a manipulated object: EBP defines no energy for them
NO_ENERGY_FAMILIES = ("fetch_reach", "point_mass", "hand_reach")


def _check_family(family: str) -> None:
    if family in NO_ENERGY_FAMILIES:
        raise ValueError(
            f"family={family!r} has no EBP energy definition (its goal is not a manipulated "
            f"object); pass energy_fn=... to EBPSampler to define one. Families with an energy "
            f"definition: {ENERGY_FAMILIES}."
        )
    if family not in ENERGY_FAMILIES:
        raise ValueError(
            f"Unknown family {family!r}: expected one of {ENERGY_FAMILIES} (or pass energy_fn=... "
            f"to EBPSampler)."
        )


def _rotation_angle(q_prev: torch.Tensor, q_next: torch.Tensor) -> torch.Tensor:
    """Angle in ``[0, π]`` of the relative rotation ``q_prev^{-1} ⊗ q_next`` (unit quaternions)."""
    q_prev = q_prev / q_prev.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    q_next = q_next / q_next.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    # scalar part of conj(a) ⊗ b is the 4-d dot product a·b; its vector part has norm sqrt(1 - (a·b)²)
    w = (q_prev * q_next).sum(-1).abs().clamp(max=1.0)  # |w|: q and -q are the same rotation
    v = (1.0 - w * w).clamp_min(0.0).sqrt()
    return 2.0 * torch.atan2(v, w)


def trajectory_energy(
    achieved_goals: torch.Tensor,
    *,
    family: str,
    mass: float = 1.0,
    g: float = 9.81,
    delta_t: float = 0.04,
    clip_energy: float | None = 0.5,
    w_potential: float = 1.0,
    w_linear: float = 1.0,
    w_rotational: float = 1.0,
    include_first: bool = True,
) -> torch.Tensor:
    r"""EBP's trajectory energy of ``n`` trajectories of achieved goals ``[n, L, G]``.

    ``L`` is ``T + 1`` (the initial achieved goal followed by the ``T`` post-step ones, as
    EBP uses) or ``T`` (post-step ones only). With positions ``p_t = ag_t[0:3]`` and
    heights ``z_t = ag_t[2]``, for ``t = 1 .. L-1``:

    * potential energy ``U_t = m · g · (z_t − z_0)``,
    * linear kinetic energy ``K_t = ½ · m · |(p_t − p_{t−1}) / Δt|²``,
    * rotational kinetic energy (``family="hand"`` only, goal ``[x, y, z, qw, qx, qy, qz]``,
      unit inertia): ``R_t = ½ · ω_t²`` with ``ω_t = θ_t / Δt`` and
      ``θ_t = 2 · atan2(|vec(r_t)|, |w(r_t)|)`` the angle of the relative rotation
      ``r_t = q_{t−1}^{-1} ⊗ q_t`` (in ``[0, π]``; ``q`` and ``−q`` give the same angle);
      ``R_t = 0`` for ``"fetch"``,
    * ``E_t = w_potential · U_t + w_linear · K_t + w_rotational · R_t``,
    * transition energy ``e_1 = clip(E_1, 0, clip_energy)`` and
      ``e_t = clip(E_t − E_{t−1}, 0, clip_energy)`` for ``t = 2 .. L-1`` (no upper clip when
      ``clip_energy`` is None): the EBP code's ``energy_transition``, whose first entry is
      ``E_1`` itself (``baselines/her/replay_buffer.py``, ``store_episode``),
    * trajectory energy ``Σ_t e_t``.

    Args:
        achieved_goals: ``[n, L, G]`` achieved goals of the object (``G = 3`` for
            ``"fetch"``, ``G = 7`` for ``"hand"``).

    Keyword Args:
        family: ``"fetch"`` (Push/Slide/PickAndPlace) or ``"hand"`` (Block/Egg/Pen).
            ``"fetch_reach"``, ``"point_mass"`` and ``"hand_reach"`` have no energy
            definition and raise ``ValueError``.
        mass, g, delta_t: object mass, gravity and the env's control step (EBP: 1, 9.81, 0.04).
        clip_energy: upper clip of each transition energy.
        w_potential, w_linear, w_rotational: weights of the three terms.
        include_first: keep ``e_1`` (default, as the EBP code). ``False`` sums ``t = 2 .. L-1``
            only, as this library did before 22 Dec 2026 (its committed EBP runs; on Fetch,
            where the object rests at reset, ``e_1`` is about 1e-7 of an episode's 0.04-0.05).

    Returns:
        ``[n]`` trajectory energies (float32 for float32 inputs, computed in float64).

    Examples:
        >>> import torch
        >>> ag = torch.tensor([[[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.04, 0.0, 0.04]]])
        >>> trajectory_energy(ag, family="fetch")  # e_1 = E_1 = K_1 = 0.5, e_2 = U_2 = 9.81 * 0.04 -> 0.3924
        tensor([0.8924])
        >>> trajectory_energy(ag, family="fetch", include_first=False)
        tensor([0.3924])
    """
    _check_family(family)
    if not isinstance(achieved_goals, torch.Tensor) or achieved_goals.ndim != 3:
        shape = (
            tuple(achieved_goals.shape) if isinstance(achieved_goals, torch.Tensor) else type(achieved_goals).__name__
        )
        raise ValueError(f"achieved_goals must be a tensor of shape [n, L, G], got {shape}.")
    need = 7 if family == "hand" else 3
    if achieved_goals.shape[-1] < need:
        raise ValueError(
            f"family={family!r} needs achieved goals with at least {need} components "
            f"({'position + quaternion (w, x, y, z)' if family == 'hand' else 'object position'}), "
            f"got shape {tuple(achieved_goals.shape)}."
        )
    if delta_t <= 0:
        raise ValueError(f"delta_t must be > 0, got {delta_t}.")
    if clip_energy is not None and clip_energy < 0:
        raise ValueError(f"clip_energy must be >= 0 or None, got {clip_energy}.")
    out_dtype = achieved_goals.dtype if achieved_goals.is_floating_point() else torch.float32
    n, length = achieved_goals.shape[:2]
    if length < (2 if include_first else 3):  # no transition energy
        return torch.zeros(n, dtype=out_dtype, device=achieved_goals.device)
    ag = achieved_goals.to(torch.float64)
    pos = ag[..., :3]
    potential = mass * g * (pos[:, 1:, 2] - pos[:, :1, 2])  # [n, L-1]
    velocity = (pos[:, 1:] - pos[:, :-1]) / delta_t
    kinetic = 0.5 * mass * velocity.pow(2).sum(-1)  # [n, L-1]
    energy = w_potential * potential + w_linear * kinetic
    if family == "hand":
        quat = ag[..., 3:7]
        omega = _rotation_angle(quat[:, :-1], quat[:, 1:]) / delta_t
        energy = energy + w_rotational * 0.5 * omega.pow(2)
    transition = energy[:, 1:] - energy[:, :-1]
    if include_first:
        transition = torch.cat([energy[:, :1], transition], dim=1)
    transition = transition.clamp_min(0.0)
    if clip_energy is not None:
        transition = transition.clamp_max(clip_energy)
    return transition.sum(-1).to(out_dtype)


class EBPSampler(HERSampler):
    """Energy-Based Prioritization over an episode storage, with HER ``future`` goals.

    One priority per stored episode (row), fixed when the episode is written:
    ``p_e ∝ E_e^(1 / (temperature + 0.01))`` with ``E_e`` the :func:`trajectory_energy`
    of the row's achieved goals (or ``energy_fn``). A batch draws rows ``e ~ p``, then
    ``t`` uniform in ``[0, T-1]``, then a HER ``future`` goal with probability
    ``1 − 1/(1 + replay_k)`` (same ``info``/``last_draw`` contract as
    :class:`~torchrl_hcg.data.HERSampler`, so :class:`~torchrl_hcg.data.HERRelabel`
    applies it). If every stored energy is equal (zero included) the rows are drawn
    uniformly with the same draws as :class:`~torchrl_hcg.data.HERSampler`, so EBP without
    an energy signal gives HER's batches bit for bit (``tests/test_equivalence.py``).

    TorchRL calls ``sampler.extend(index)`` after each write without the storage, so
    :meth:`extend` only marks the written rows stale; the next :meth:`sample` reads the
    achieved goals of the stale rows alone (O(new steps)), computes their energies and
    writes the priorities into a TorchRL sum segment tree
    (``torchrl._torchrl.SumSegmentTreeFp64``, the structure behind
    :class:`~torchrl.data.PrioritizedSampler`), from which rows are drawn in O(log N).
    An overwritten row (wrap-around) gets the energy of its new episode.

    The energy trajectory is ``[initial_achieved_goal_key[:, 0], achieved_goal_key[:, :]]``,
    i.e. ``[n, T+1, G]`` as in EBP, when the storage holds ``initial_achieved_goal_key``,
    and ``achieved_goal_key`` alone (``[n, T, G]``) otherwise; ``energy_fn`` receives that
    tensor and returns ``[n]`` non-negative energies.

    Args:
        family: ``"fetch"`` or ``"hand"``; may be None when ``energy_fn`` is given.
            ``"fetch_reach"``, ``"point_mass"``, ``"hand_reach"`` need ``energy_fn``.

    Keyword Args:
        energy_fn: custom ``[n, L, G] -> [n]`` energy (replaces :func:`trajectory_energy`).
        clip_energy: upper clip of each transition energy (brief/EBP README: 0.5).
        temperature: EBP's temperature; the exponent is ``1 / (temperature + 0.01)``.
            Default 1.0, the default of EBP's ``train.py``.
        replay_k: HER ratio, relabel probability ``1 − 1/(1 + replay_k)``.
        achieved_goal_key: post-step achieved goals (HER goals and energy).
        initial_achieved_goal_key: pre-step achieved goal, whose step 0 starts the energy
            trajectory if stored (None: never used).
        energy_kwargs: extra keyword arguments of :func:`trajectory_energy`
            (``mass``, ``g``, ``delta_t``, ``w_*``).
        goal_key, mask_key: info keys, as for HER.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import make_episode_buffer
        >>> sampler = EBPSampler("fetch")
        >>> rb = make_episode_buffer(capacity=40, horizon=5, sampler=sampler, batch_size=8,
        ...     generator=torch.Generator().manual_seed(0))
        >>> ag = torch.zeros(4, 5, 3)
        >>> ag[1, :, 2] = torch.linspace(0.0, 0.04, 5)  # only episode 1 lifts the object
        >>> _ = rb.extend(TensorDict({"achieved_goal": ag, "next": {"achieved_goal": ag}}, [4, 5]))
        >>> batch = rb.sample()
        >>> batch["index"][:, 0].unique().tolist()
        [1]
        >>> sampler.energies[:4]
        tensor([0.0000, 0.4236, 0.0000, 0.0000])
    """

    def __init__(
        self,
        family: str | None = None,
        *,
        energy_fn: EnergyFn | None = None,
        clip_energy: float | None = 0.5,
        temperature: float = 1.0,
        replay_k: float = 4.0,
        achieved_goal_key: NestedKey = ("next", "achieved_goal"),
        initial_achieved_goal_key: NestedKey | None = "achieved_goal",
        energy_kwargs: dict[str, float] | None = None,
        goal_key: str = "her_goal",
        mask_key: str = "her_mask",
    ) -> None:
        super().__init__("future", replay_k, achieved_goal_key=achieved_goal_key, goal_key=goal_key, mask_key=mask_key)
        if energy_fn is None:
            if family is None:
                raise ValueError("EBPSampler needs a family ('fetch' or 'hand') or an energy_fn.")
            _check_family(family)
        elif not callable(energy_fn):
            raise TypeError(f"energy_fn must be callable, got {type(energy_fn).__name__}.")
        if temperature + 0.01 <= 0:
            raise ValueError(f"temperature must be > -0.01 (exponent 1/(temperature+0.01)), got {temperature}.")
        if clip_energy is not None and clip_energy < 0:
            raise ValueError(f"clip_energy must be >= 0 or None, got {clip_energy}.")
        self.family = family
        self.energy_fn = energy_fn
        self.clip_energy = clip_energy
        self.temperature = float(temperature)
        self.initial_achieved_goal_key = initial_achieved_goal_key
        self.energy_kwargs = dict(energy_kwargs or {})
        self._energy = torch.zeros(0, dtype=torch.float64)  # per row
        self._stale = torch.zeros(0, dtype=torch.bool)  # per row: written since its energy was computed
        self._tree = None
        self._tree_capacity = 0
        self._tree_valid = False

    # ------------------------------------------------------------------ bookkeeping
    @property
    def exponent(self) -> float:
        """``1 / (temperature + 0.01)``."""
        return 1.0 / (self.temperature + 0.01)

    @property
    def energies(self) -> torch.Tensor:
        """Per-row trajectory energies computed so far (stale rows not yet refreshed)."""
        return self._energy.to(torch.float32)

    def _grow(self, size: int) -> None:
        if size > self._energy.numel():
            extra = size - self._energy.numel()
            self._energy = torch.cat([self._energy, torch.zeros(extra, dtype=torch.float64)])
            self._stale = torch.cat([self._stale, torch.zeros(extra, dtype=torch.bool)])

    @staticmethod
    def _rows_of(index: Any) -> torch.Tensor:
        if isinstance(index, tuple):
            rows = torch.as_tensor(index[0])
        else:
            rows = torch.as_tensor(index)
            if rows.ndim == 2:  # [k, 2] (row, t) pairs of an ndim=2 storage
                rows = rows[:, 0]
        return rows.reshape(-1).long().cpu().unique()

    def extend(self, index: torch.Tensor | tuple) -> None:
        """Marks the rows written at ``index`` stale (their energy is computed at the next sample)."""
        rows = self._rows_of(index)
        if rows.numel() == 0:
            return
        self._grow(int(rows.max()) + 1)
        self._stale[rows] = True

    def add(self, index: int | torch.Tensor | tuple) -> None:
        """Same as :meth:`extend` (marks the written row stale)."""
        self.extend(index)

    def _trajectories(self, storage: TensorStorage, rows: torch.Tensor, horizon: int) -> torch.Tensor:
        rr = rows[:, None].expand(-1, horizon)
        tt = torch.arange(horizon)[None].expand(rows.numel(), -1)
        traj = read_storage(storage, self.achieved_goal_key, (rr, tt))
        key = self.initial_achieved_goal_key
        if key is not None and key in storage._storage.keys(True, True):
            first = read_storage(storage, key, (rows, torch.zeros_like(rows)))
            traj = torch.cat([first.unsqueeze(1).to(traj.dtype), traj], 1)
        return traj

    def compute_energy(self, trajectories: torch.Tensor) -> torch.Tensor:
        """Energies ``[n]`` of achieved-goal trajectories ``[n, L, G]`` (``energy_fn`` if given)."""
        if self.energy_fn is not None:
            energy = torch.as_tensor(self.energy_fn(trajectories))
        else:
            energy = trajectory_energy(
                trajectories, family=self.family, clip_energy=self.clip_energy, **self.energy_kwargs
            )
        if energy.shape != trajectories.shape[:1]:
            raise ValueError(
                f"energy_fn must return one energy per trajectory, shape [{trajectories.shape[0]}], "
                f"got {tuple(energy.shape)}."
            )
        energy = energy.detach().to(torch.float64).cpu()
        if not bool(torch.isfinite(energy).all()) or bool((energy < 0).any()):
            raise ValueError(f"Trajectory energies must be finite and >= 0, got {energy.tolist()}.")
        return energy

    def _refresh(self, storage: TensorStorage, num_rows: int, horizon: int) -> None:
        self._grow(num_rows)
        capacity = int(storage._storage.shape[0]) if getattr(storage, "_storage", None) is not None else num_rows
        capacity = max(capacity, num_rows, self._energy.numel())
        if _SumTree is not None and (self._tree is None or self._tree_capacity < capacity):
            self._tree = _SumTree(capacity)
            self._tree_capacity = capacity
            self._tree_valid = False
        stale = self._stale[:num_rows].nonzero().squeeze(-1)
        if stale.numel():
            self._energy[stale] = self.compute_energy(self._trajectories(storage, stale, horizon))
            self._stale[stale] = False
            logger.debug("EBP: energies of %d new rows, mean %.4f", stale.numel(), float(self._energy[stale].mean()))
        if self._tree is not None:
            if not self._tree_valid:
                rows = torch.arange(self._energy.numel())
                self._tree[rows] = self._energy.pow(self.exponent)
                self._tree_valid = True
            elif stale.numel():
                self._tree[stale] = self._energy[stale].pow(self.exponent)

    def draw_episodes(self, num_episodes: int, batch_size: int) -> torch.Tensor:
        """Rows ``e ~ p ∝ E^(1/(temperature+0.01))`` over the first ``num_episodes`` rows.

        With the segment tree a draw costs O(log N) per sample (no pass over all rows).
        """
        energy = self._energy[:num_episodes]
        if num_episodes and bool((energy == energy[0]).all()):
            # equal energies (all zero included): uniform rows, drawn exactly as HERSampler
            # draws them, so EBP without an energy signal is HER batch for batch
            return self._randint(num_episodes, batch_size)
        if self._tree is None:
            priority = energy.pow(self.exponent)
            if not float(priority.sum()) > 0.0:  # every energy is zero: uniform, no 0/0
                return self._randint(num_episodes, batch_size)
            return torch.multinomial(priority, batch_size, replacement=True, generator=self._generator())
        total = float(self._tree.query(0, num_episodes))
        if not total > 0.0:
            return self._randint(num_episodes, batch_size)
        mass = torch.rand(batch_size, generator=self._generator(), dtype=torch.float64) * total
        ep = torch.as_tensor(self._tree.scan_lower_bound(mass)).long().clamp_max(num_episodes - 1)
        bad = self._energy[ep] == 0  # float round-off at a bucket edge: redraw those exactly
        if bool(bad.any()):
            priority = self._energy[:num_episodes].pow(self.exponent)
            ep[bad] = torch.multinomial(priority, int(bad.sum()), replacement=True, generator=self._generator())
        return ep

    def sample(self, storage: Storage, batch_size: int) -> tuple[tuple[torch.Tensor, torch.Tensor], dict]:
        num_episodes, horizon = _episode_shape(storage)
        self._refresh(storage, num_episodes, horizon)
        ep = self.draw_episodes(num_episodes, batch_size)
        t = self._randint(horizon, batch_size)
        mask = self.draw_mask(batch_size)
        goals = self.hindsight_goals(storage, ep, t, num_episodes, horizon)
        mask = mask.to(goals.device)  # cpu draws, the storage's device (HERSampler.sample)
        info = {self.goal_key: goals, self.mask_key: mask}
        self.last_draw = dict(info)
        return (ep, t), info

    def episode_probabilities(self, num_episodes: int | None = None) -> torch.Tensor:
        """Current row probabilities (uniform when every energy is zero); stale rows count as 0."""
        priority = self._energy[: (num_episodes or self._energy.numel())].pow(self.exponent)
        total = priority.sum()
        return priority / total if total > 0 else torch.full_like(priority, 1.0 / max(priority.numel(), 1))

    # ------------------------------------------------------------------ state
    def _empty(self) -> None:
        super()._empty()
        self._energy = torch.zeros(0, dtype=torch.float64)
        self._stale = torch.zeros(0, dtype=torch.bool)
        self._tree = None
        self._tree_capacity = 0
        self._tree_valid = False

    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "family": self.family,
            "temperature": self.temperature,
            "clip_energy": self.clip_energy,
            "energy": self._energy.clone(),
            "stale": self._stale.clone(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        if state_dict.get("family", self.family) != self.family:
            raise ValueError(
                f"Sampler state is for family {state_dict['family']!r}, this sampler uses {self.family!r}."
            )
        energy = torch.as_tensor(state_dict["energy"], dtype=torch.float64)
        stale = torch.as_tensor(
            state_dict.get("stale", torch.zeros(energy.numel(), dtype=torch.bool)), dtype=torch.bool
        )
        if stale.shape != energy.shape:
            raise ValueError(
                f"Sampler state: 'stale' {tuple(stale.shape)} does not match 'energy' {tuple(energy.shape)}."
            )
        self._energy = energy.clone()
        self._stale = stale.clone()
        self.temperature = float(state_dict.get("temperature", self.temperature))
        self.clip_energy = state_dict.get("clip_energy", self.clip_energy)
        self._tree_valid = False

    def dumps(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "ebp_sampler.pt")

    def loads(self, path: str | Path) -> None:
        """Restores a state written by :meth:`dumps`; the file holds tensors, numbers and
        strings only and is read with ``weights_only=True`` (no code runs from it)."""
        path = Path(path) / "ebp_sampler.pt"
        if path.exists():
            self.load_state_dict(torch.load(path, weights_only=True, map_location="cpu"))

    def __repr__(self) -> str:
        energy = "energy_fn" if self.energy_fn is not None else f"family={self.family!r}"
        return (
            f"{type(self).__name__}({energy}, temperature={self.temperature}, clip_energy={self.clip_energy}, "
            f"replay_k={self.replay_k})"
        )
