"""The neighbour lists with their evaluation and grid searches compiled, and what the fused
kernel needs from them.

:class:`CompiledPairList` and :class:`CompiledObstaclePairList` are
:class:`testbed.core.spatial.PairList` and :class:`testbed.core.spatial.ObstaclePairList` whose
candidates are evaluated by ``kernels._pair_eval`` / ``_obstacle_eval`` and whose large
rebuilds use the compiled grid searches, the same values bit for bit; and which a caller
that evaluates the candidates itself (the fused kernel of the paper's law) can bring up to
date (``prepare``), read (``candidates``, ``complete_for``) and tell of its evaluation
(``evaluated_elsewhere``).
"""

from __future__ import annotations

import math

import numpy as np

from ..core.arrays import EMPTY_2, EMPTY_F, EMPTY_I
from ..core.spatial import BRUTE_MAX_OBSTACLE_PAIRS, BRUTE_MAX_PAIRS, ObstaclePairList, PairList
from . import kernels as _compiled


class CompiledPairList(PairList):
    """:class:`PairList`, compiled (see the module's text)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._eval = _compiled.pair_eval_kernel()

    def evaluate(self, positions, cutoff, motion, geometry):
        """The evaluation branch of :meth:`PairList.__call__` with the compiled kernel."""
        ci, cj = self.candidates
        p = len(ci)
        i, j, d, rel, res = (np.empty(p, dtype=np.intp), np.empty(p, dtype=np.intp),
                             np.empty(p), np.empty((p, 2)), np.empty(2))
        cut2 = cutoff * cutoff
        self._eval(positions, ci, cj, cut2, i, j, d, rel, res)
        best, kept = float(res[0]), int(res[1])
        if self.gap_bound and motion is not None:
            self.note_gap(math.sqrt(best))
        self.note_min(best, kept)
        if kept:
            return (i[:kept], j[:kept], d[:kept], rel[:kept]) if geometry \
                else (i[:kept], j[:kept], d[:kept])
        return (EMPTY_I, EMPTY_I, EMPTY_F, EMPTY_2) if geometry else (EMPTY_I, EMPTY_I, EMPTY_F)

    def grid_search(self, n: int):
        return _compiled.grid_pairs_kernel() if n * (n - 1) // 2 > BRUTE_MAX_PAIRS else None

    # ------------------------------------------------------------ for the fused kernel
    def prepare(self, positions: np.ndarray, cutoff: float | None = None, *,
                motion: float | None = None) -> None:
        """What a call does before it evaluates the candidates: the displacement check and,
        when the list no longer holds every pair within ``cutoff``, the rebuild. For a
        caller that evaluates them itself (a fused kernel), then tells
        :meth:`evaluated_elsewhere`; not with the gap bound."""
        if self.gap_bound:
            raise ValueError("prepare: a list with the gap bound is evaluated by its call")
        self.refresh(positions, float(self.cutoff if cutoff is None else cutoff), motion)

    def complete_for(self, positions: np.ndarray) -> bool:
        """Whether the list holds every pair of ``positions`` (built complete, for this
        many points, without the gap bound): a call would evaluate all its candidates."""
        return (self.complete and not self.gap_bound
                and self.reference_shape == positions.shape)

    def evaluated_elsewhere(self, best_d2: float, kept: int = 0) -> None:
        """The candidates were evaluated by the caller (a fused kernel, as
        :meth:`PairList.__call__` does, after :meth:`prepare` or with a complete list): their
        smallest squared distance ``best_d2`` and how many pairs were within the cutoff
        set ``min_d2`` as the call sets it."""
        self.min_d2 = None
        if len(self.candidates[0]):
            self.note_min(best_d2, kept)


class CompiledObstaclePairList(ObstaclePairList):
    """:class:`ObstaclePairList`, compiled (see the module's text)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._eval = _compiled.obstacle_eval_kernel()

    def evaluate(self, positions, reach, motion, reach_max, geometry):
        """The evaluation branch of :meth:`__call__` with the compiled kernel."""
        ci, ck, cc, cr = self.candidates
        p = len(ci)
        surf_all, i, k = np.empty(p), np.empty(p, dtype=np.intp), np.empty(p, dtype=np.intp)
        surf, rel, dist, res = np.empty(p), np.empty((p, 2)), np.empty(p), np.empty(2)
        self._eval(positions, ci, ck, cc, cr, reach, surf_all, i, k, surf, rel, dist, res)
        kept = int(res[1])
        if self.gap_bound and motion is not None and reach_max is not None:
            self.note_gap(float(res[0]))
        self.note_surfaces(surf_all)
        if kept:
            return (i[:kept], k[:kept], surf[:kept], rel[:kept], dist[:kept]) if geometry \
                else (i[:kept], k[:kept], surf[:kept])
        return (EMPTY_I, EMPTY_I, EMPTY_F, EMPTY_2, EMPTY_F) if geometry \
            else (EMPTY_I, EMPTY_I, EMPTY_F)

    def grid_search(self, n: int, m: int):
        if self.index.has_tree and n * m > BRUTE_MAX_OBSTACLE_PAIRS:
            return _compiled.grid_near_kernel()  # where the tree would be
        return None

    # ------------------------------------------------------------ for the fused kernel
    def prepare(self, positions: np.ndarray, reach: np.ndarray, *, motion: float | None = None,
                reach_max: float | None = None) -> None:
        """What a call does before it evaluates the candidates (``reach``: (N,) float64,
        at least one UAV and obstacle): the displacement check and, when the list no longer
        holds every pair within reach, the rebuild. For a caller that evaluates them itself
        (a fused kernel), then tells :meth:`evaluated_elsewhere`; not with the gap bound."""
        if self.gap_bound:
            raise ValueError("prepare: a list with the gap bound is evaluated by its call")
        self.refresh(positions, reach, motion, reach_max)

    def complete_for(self, positions: np.ndarray) -> bool:
        """Whether the list holds every UAV-obstacle pair of ``positions`` (built complete,
        for this many UAVs and at least one obstacle, without the gap bound)."""
        return (self.complete and not self.gap_bound and len(self.index) > 0
                and self.reference_shape == positions.shape)

    def evaluated_elsewhere(self, surf_all: np.ndarray) -> None:
        """The candidates were evaluated by the caller (a fused kernel, as :meth:`__call__`
        does, after :meth:`prepare` or with a complete list): record every candidate's
        surface distance and the room they cover."""
        if len(self.candidates[0]):
            self.note_surfaces(surf_all)
        else:
            self.all_i = self.all_surf = None
            self.room = -math.inf


def list_types(compiled: bool | None) -> tuple[type, type]:
    """(the UAV pair list, the UAV-obstacle pair list) of a run: compiled where the kernels
    run (``compiled`` None: when numba is installed), else numpy's; the same values."""
    if _compiled.use(compiled):
        return CompiledPairList, CompiledObstaclePairList
    return PairList, ObstaclePairList
