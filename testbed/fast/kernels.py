"""Compiled array passes and the fused step, for speed.

The paper's law itself is :mod:`testbed.control.terms` (compiled by ``core.jit.law``);
the kernels here call it. Each kernel does, element by element and in the same order, the
floating-point operations of the plain form it replaces, so the two agree bit for bit
(tests/test_compiled.py checks it on random inputs and on whole runs):

- :func:`paper_complete_kernel`: for small swarms, whose neighbour lists hold every pair,
  the protocol's whole step in one call: the speeds and d0, both lists' evaluation, the
  law and the energy (``control.terms.paper_law``, ``control.terms.energy``);
- the world's own passes and substep loop are :mod:`testbed.core.engine`'s, which the
  control steps below call;
- :func:`control_step_kernel`: for the paper protocol on a small swarm, a whole control
  step of ``sim.simulate``'s loop in one call (``_control_step``: the complete step above,
  eq. (14), the force write, the substeps, the closed-form path and the audit), its
  constant arrays passed by address (``_control_packed``: a call's cost is mostly the
  conversion of each array argument);
- :func:`control_chunk_kernel`: control steps in a row, each as ``_control_packed``, with
  each step's metrics sample and the world's notes (``fast.stepper.FusedStep.chunk``), until a
  step the loop must finish itself (the metrics take the samples'
  running values by ``core.metrics.running_after``).

Only operations whose numpy and compiled results are the same IEEE-754 operation are used:
+, -, *, /, sqrt, min/max, copysign, squares as products, no fused multiply-add (numba
does not contract without fastmath), no transcendental function (numpy's arctan2 and the
C library's atan2 differ in the last bit on about 7 % of inputs on this machine: eq. (14)
tests a turn without atan2 and gets cos, sin and tan of theta from numpy, once), and no
reduction whose order numpy chooses. The kernels compile on first use and are cached on
disk by numba."""

from __future__ import annotations

import importlib.metadata
import math
from functools import cache

import numpy as np

from ..core.engine import (C_EACH, C_SPACE, audit_every_pair, c_call3, closed_form_path,
                           run_substeps, segments_and_travel)  # the world step's parts
from ..control.terms import F_CAPPED, P_CAP, energy as _energy, paper_law as _paper_law, \
    received_consensus as _received_consensus, speeds as _speeds, typed as _typed_laws
from ..core.comms import STEP_SPEC as _LINKS_SPEC, links_step as _links_step
from ..core.jit import signature, typed
from ..core.limits import SIGNATURE as _ADMISSIBLE, admissible_step as _admissible
from ..core.spatial import compiled as _spatial_law, obstacle_eval as _obstacle_eval, \
    pair_eval as _pair_eval
from ..core.metrics import running_step as _running_step, spread as _spread, \
    spreads as _spreads


@cache
def _numba():
    """numba, from its owner :mod:`testbed.core.jit`, imported when a kernel is first built
    or asked for, not with this module."""
    from ..core import jit

    return jit.numba


def version() -> str:
    """numba's version, from its installed distribution."""
    return importlib.metadata.version("numba")


def _paper_complete_step(x, v, v0,
                         speeds, d0, surf_all, oi, osurf, pi, pj, pd, cons, att, rep, coll, damp,
                         u, weight_on,
                         dprm, oci, ock, occ, ocr, pci, pcj, cut2, offsets, goals, att_mask,
                         ptr, idx, val, cons_in, e0, e1, prm, flg,
                         reach, ext, ok, orel, odist, ores, prel, pres, e_edges, u_att, u_rep,
                         u_pair, dv):
    """The paper protocol's whole step with complete neighbour lists (small swarms), its
    arguments in three groups: the state, the outputs (fresh each step), the constants
    and work arrays: the
    speeds, d0 = d0_min + k0 s (dprm = [d0_min, k0]) and the reach min(d0, cap), the
    speeds' extremes ext = [min, max] (nan-propagating, as numpy's reductions), then
    ``core.spatial``'s ``obstacle_eval`` (reach) and ``pair_eval`` (cut2) on every pair, then
    ``control.terms.paper_law`` on the pairs they keep (the functions PaperProtocol's
    step calls). u_rep and u_pair get the kept pairs' terms first. ext = [min, max, V,
    weight count]: V of eq. (20) by ``control.terms.energy`` (reach is its work array
    after the lists)."""
    _speeds(x, v, x, dprm, prm[P_CAP] if flg[F_CAPPED] else math.inf, False, speeds, d0,
            reach, ext)
    _obstacle_eval(x, oci, ock, occ, ocr, reach, surf_all, oi, ok, osurf, orel, odist, ores)
    _pair_eval(x, pci, pcj, cut2, pi, pj, pd, prel, pres)
    ko = int(ores[1])
    kp = int(pres[1])
    _paper_law(x, v, offsets, goals, att_mask, ptr, idx, val, cons_in, e0, e1, d0, d0,
               oi[:ko], osurf[:ko], orel[:ko], odist[:ko], pi[:kp], pj[:kp], pd[:kp],
                  prel[:kp], v0, prm, flg, cons, att, rep, coll, damp, u, weight_on, e_edges,
                  u_att, u_rep[:ko], u_pair[:kp], dv)
    _energy(e_edges, u_att, att_mask, u_rep[:ko], u_pair[:kp], dv, weight_on, prm, flg,
            reach, ext)


# ---------------------------------------------------------------- one control step
_paper_complete_i = None


def _control_step(x, v, v0,
                  speeds, d0, surf_all, oi, osurf, pi, pj, pd, cons, att, rep, coll, damp, u,
                  weight_on, vel, acc, hc, sc, xv, cnt, clr,
                  dprm, oci, ock, occ, ocr, pci, pcj, cut2, offsets, goals, att_mask,
                  ptr, idx, val, cons_in, e0, e1, prm, flg,
                  reach, ext, ok, orel, odist, ores, prel, pres, e_edges, u_att, u_rep, u_pair,
                  dv,
                  dt, min_s, max_s, kind, tan_t, cos_t, sin_t, hover, max_acc,
                  mass2, force, calls, num, h, n_sub, flag, path, mh, c2, seg, travel, tmax,
                  radii, centers, oradii, r_max, audit, ci, ck, cj, hits, depth, res, mins,
                  rcalls, fnum, inum, raw):
    """One control step of the simulation loop for the paper protocol on a small swarm,
    in one call, as the loop's parts do it one after the other: the protocol
    (:func:`_paper_complete_step`), the metrics' values of the state, then the rest of the
    step as for any controller (:func:`_world_step`: the finiteness of the state and u,
    eq. (14), the force write, the substeps, the closed-form path, the audit and the next
    state's read into xv; cnt = [heading clamps, speed clamps, 1 when xv was read]).
    clr = [the smallest surface clearance osurf - r_i of the kept UAV-obstacle pairs
    and surf_all - r_i of every candidate (nan-propagating, as numpy's minimum; inf for
    none), then ``core.metrics.spread``'s values for x - offsets and v]. Returns
    :func:`_world_step`'s: -1 for a state or u not finite, else the index of the next
    substep to run (n_sub when every substep ran)."""
    cnt[2] = 0
    _paper_complete_i(x, v, v0, speeds, d0, surf_all, oi, osurf, pi, pj, pd, cons, att, rep,
                      coll, damp, u, weight_on, dprm, oci, ock, occ, ocr, pci, pcj, cut2,
                      offsets, goals, att_mask, ptr, idx, val, cons_in, e0, e1, prm, flg,
                      reach, ext, ok, orel, odist, ores, prel, pres, e_edges, u_att, u_rep,
                      u_pair, dv)
    lo = math.inf
    for p in range(int(ores[1])):
        c = osurf[p] - radii[oi[p]]
        if lo == lo and (c < lo or c != c):
            lo = c
    clr[0] = lo
    lo = math.inf
    for p in range(oci.shape[0]):
        c = surf_all[p] - radii[oci[p]]
        if lo == lo and (c < lo or c != c):
            lo = c
    clr[1] = lo
    n = x.shape[0]
    for i in range(n):  # the metrics' spreads of x - offsets and v (dv is free now)
        for c in range(2):
            dv[i, c] = x[i, c] - offsets[i, c]
    clr[2], clr[3], clr[4] = _spread(dv)
    clr[5] = _spread(v)[2]
    return _world_step_i(x, v, u, vel, acc, hc, sc, xv, cnt,
                         dt, min_s, max_s, kind, tan_t, cos_t, sin_t, hover, max_acc,
                         mass2, force, calls, num, h, n_sub, flag, path, mh, c2, seg, travel,
                         tmax, radii, centers, oradii, r_max, audit, ci, ck, cj, hits, depth,
                         res, mins, rcalls, fnum, inum, raw)


def _world_step(x, v, u, vel, acc, hc, sc, xv, cnt,
                dt, min_s, max_s, kind, tan_t, cos_t, sin_t, hover, max_acc,
                mass2, force, calls, num, h, n_sub, flag, path, mh, c2, seg, travel, tmax,
                radii, centers, oradii, r_max, audit, ci, ck, cj, hits, depth, res, mins,
                rcalls, fnum, inum, raw):
    """The part of a control step after the controller, for any controller, as the loop's
    parts do it one after the other: the finiteness of the state (x, v) and of u (when
    either is not finite, returns -1 here), eq. (14) (``core.limits.admissible_step``), the force
    ``mass2 * acc`` into the engine's force buffer, the substeps (:func:`run_substeps`,
    stopping after the first substep with a callback record) and, if no callback ran,
    World.advance's closed-form path, the audit's travel and, with ``audit`` (else the
    world audits through its lists after this returns), the brute-force audit
    (``testbed.core.engine``: :func:`closed_form_path`, :func:`segments_and_travel`,
    :func:`audit_every_pair`), then the next state
    read from the engine as World.read does (pymunk's batched getter for the record
    rcalls[1] into the buffer ``raw`` views, its counts fnum and inum reset first) into
    xv = [positions, velocities]. cnt = [heading clamps, speed clamps, 1 when xv was
    read]. Returns the index of the next substep to run (n_sub when every substep ran)."""
    cnt[2] = 0
    n = x.shape[0]
    for i in range(n):
        for c in range(2):
            if not (math.isfinite(u[i, c]) and math.isfinite(x[i, c])
                    and math.isfinite(v[i, c])):
                return -1
    _admissible(v, u, dt, min_s, max_s, kind, tan_t, cos_t, sin_t, hover, max_acc,
                  vel, acc, hc, sc)
    cnt[0] = 0
    cnt[1] = 0
    for i in range(n):
        cnt[0] += hc[i]
        cnt[1] += sc[i]
        for c in range(2):
            force[i, c] = mass2[i, c] * acc[i, c]
            path[0, i, c] = x[i, c]
    flag[1] = 0
    s0 = run_substeps(calls, num, h, 0, n_sub, flag, True)
    if flag[1] != 0:
        return s0
    closed_form_path(x, v, acc, mh, c2, path, n_sub)
    segments_and_travel(path, seg, travel, tmax)
    if audit != 0:
        audit_every_pair(path, seg, travel, radii, centers, oradii, 2.0 * r_max + 2.0 * tmax[0],
                         ci, ck, cj, hits, depth, res, mins)
    fnum[0] = 0  # the getter writes the buffer from its start
    inum[0] = 0
    c_call3(calls[C_EACH], calls[C_SPACE], rcalls[0], rcalls[1])
    for i in range(n):
        xv[0, i, 0] = raw[i, 0]
        xv[0, i, 1] = raw[i, 1]
        xv[1, i, 0] = raw[i, 2]
        xv[1, i, 1] = raw[i, 3]
    cnt[2] = 1
    return n_sub


_world_step_i = None


def _world_packed(x, v, u, va, flags, xv, cnt, pk, dt, h, n_sub, r_max, audit):
    """:func:`_world_step` with 13 arguments instead of 47: the outputs in va = [the
    admissible velocity, acceleration] and flags = [heading_clamped, speed_clamped], the
    next state's xv and cnt, the 33 constant and work arrays by address (pk,
    :func:`pack_arrays` with ``WORLD_PACKED``)."""
    return _world_step_i(
        x, v, u, va[0], va[1], flags[0], flags[1], xv, cnt,
        dt, _vf1(pk, 0), _vf1(pk, 1), _vi1(pk, 2), _vf1(pk, 3), _vf1(pk, 4), _vf1(pk, 5),
        _vf1(pk, 6), _vf1(pk, 7),
        _vf2(pk, 8), _vf2(pk, 9), _vi1(pk, 10), _vj1(pk, 11), h, n_sub, _vi1(pk, 12),
        _vf3(pk, 13), _vf1(pk, 14), _vf1(pk, 15), _vf3(pk, 16), _vf1(pk, 17), _vf1(pk, 18),
        _vf1(pk, 19), _vf2(pk, 20), _vf1(pk, 21), r_max, audit, _vi1(pk, 22), _vi1(pk, 23),
        _vi1(pk, 24), _vi2(pk, 25), _vf2(pk, 26), _vi1(pk, 27), _vf1(pk, 28), _vi1(pk, 29),
        _vj1(pk, 30), _vj1(pk, 31), _vf2(pk, 32))


def _control_packed(x, v, v0, fb, ib, bb, xv, pk, cut2, dt, h, n_sub, r_max, audit):
    """:func:`_control_step` with 14 arguments instead of 94 (each array argument costs
    its conversion on every call): the outputs in three fresh blocks laid out as
    :func:`step_blocks` says (float, int, bool) and the next state's xv, the 64 constant
    and work arrays by address (pk, :func:`pack_arrays`)."""
    n, po, pp = x.shape[0], pk[4 * 1 + 1], pk[4 * 5 + 1]  # UAVs, oci's and pci's lengths
    o = 2 * n + 2 * po + pp
    f2 = fb[o : o + 16 * n].reshape((8, n, 2))
    b2 = bb.reshape((3, n))
    return _control_step_i(
        x, v, v0, fb[0:n], fb[n : 2 * n], fb[2 * n : 2 * n + po], ib[0:po],
        fb[2 * n + po : 2 * n + 2 * po], ib[po : po + pp], ib[po + pp : po + 2 * pp],
        fb[2 * n + 2 * po : o], f2[0], f2[1], f2[2], f2[3], f2[4], f2[5], b2[0], f2[6], f2[7],
        b2[1], b2[2], xv, ib[po + 2 * pp : po + 2 * pp + 3], fb[o + 16 * n : o + 16 * n + 6],
        _vf1(pk, 0), _vi1(pk, 1), _vi1(pk, 2), _vf2(pk, 3), _vf1(pk, 4), _vi1(pk, 5),
        _vi1(pk, 6), cut2, _vf2(pk, 7), _vf2(pk, 8), _vb1(pk, 9), _vi1(pk, 10), _vi1(pk, 11),
        _vf1(pk, 12), _vf2(pk, 13), _vi1(pk, 14), _vi1(pk, 15), _vf1(pk, 16), _vi1(pk, 17),
        _vf1(pk, 18), _vf1(pk, 19), _vi1(pk, 20), _vf2(pk, 21), _vf1(pk, 22), _vf1(pk, 23),
        _vf2(pk, 24), _vf1(pk, 25), _vf1(pk, 26), _vf1(pk, 27), _vf1(pk, 28), _vf1(pk, 29),
        _vf2(pk, 30), dt, _vf1(pk, 31), _vf1(pk, 32), _vi1(pk, 33), _vf1(pk, 34), _vf1(pk, 35),
        _vf1(pk, 36), _vf1(pk, 37), _vf1(pk, 38), _vf2(pk, 39), _vf2(pk, 40), _vi1(pk, 41),
        _vj1(pk, 42), h, n_sub, _vi1(pk, 43), _vf3(pk, 44), _vf1(pk, 45), _vf1(pk, 46),
        _vf3(pk, 47), _vf1(pk, 48), _vf1(pk, 49), _vf1(pk, 50), _vf2(pk, 51), _vf1(pk, 52),
        r_max, audit, _vi1(pk, 53), _vi1(pk, 54), _vi1(pk, 55), _vi2(pk, 56), _vf2(pk, 57),
        _vi1(pk, 58), _vf1(pk, 59), _vi1(pk, 60), _vj1(pk, 61), _vj1(pk, 62), _vf2(pk, 63))



_control_packed_i = None


def _paper_packed(x, v, v0, fb, ib, bb, pk, cut2):
    """:func:`_paper_complete_step` with 8 arguments instead of 54: the outputs in the
    three blocks of :func:`step_blocks` (as :func:`_control_packed` lays them out), the 31
    constant and work arrays by address (pk, :func:`pack_arrays` with ``PAPER_PACKED``:
    the first 31 of :func:`_control_packed`'s)."""
    n, po, pp = x.shape[0], pk[4 * 1 + 1], pk[4 * 5 + 1]  # UAVs, oci's and pci's lengths
    o = 2 * n + 2 * po + pp
    f2 = fb[o : o + 16 * n].reshape((8, n, 2))
    b2 = bb.reshape((3, n))
    _paper_complete_i(
        x, v, v0, fb[0:n], fb[n : 2 * n], fb[2 * n : 2 * n + po], ib[0:po],
        fb[2 * n + po : 2 * n + 2 * po], ib[po : po + pp], ib[po + pp : po + 2 * pp],
        fb[2 * n + 2 * po : o], f2[0], f2[1], f2[2], f2[3], f2[4], f2[5], b2[0],
        _vf1(pk, 0), _vi1(pk, 1), _vi1(pk, 2), _vf2(pk, 3), _vf1(pk, 4), _vi1(pk, 5),
        _vi1(pk, 6), cut2, _vf2(pk, 7), _vf2(pk, 8), _vb1(pk, 9), _vi1(pk, 10), _vi1(pk, 11),
        _vf1(pk, 12), _vf2(pk, 13), _vi1(pk, 14), _vi1(pk, 15), _vf1(pk, 16), _vi1(pk, 17),
        _vf1(pk, 18), _vf1(pk, 19), _vi1(pk, 20), _vf2(pk, 21), _vf1(pk, 22), _vf1(pk, 23),
        _vf2(pk, 24), _vf1(pk, 25), _vf1(pk, 26), _vf1(pk, 27), _vf1(pk, 28), _vf1(pk, 29),
        _vf2(pk, 30))


def _links_chunk_step_py(k, x, v, lk, pk, lrow) -> bool:
    """Step k of a run's links inside a chunk (``core.comms.links_step`` with its
    arguments by address, lk: :data:`LINKS_PACKED`, the links in force unchanged), then
    the consensus product on what was received into the law's cons_in (pk's row 13,
    ``control.terms.received_consensus``); lrow = [1, age sum, held count, stale count,
    links in force, then per pair in force 1 when fresh both ways]. False, with nothing
    else done, when the pairs holding a message both ways changed (the law's edges: the
    loop packs them again)."""
    status = _vi1(lk, 28)
    _links_step(k, x, v, _vi2(lk, 0), 0, 0, _vi1(lk, 1), _vi1(lk, 2), _vf1(lk, 3),
                _vi1(lk, 4), _vf3(lk, 5), _vb2(lk, 6), _vi2(lk, 7), _vf2(lk, 8), _vb1(lk, 9),
                _vi1(lk, 10), _vi1(lk, 11), _vi1(lk, 12), _vi1(lk, 13), _vi1(lk, 14),
                _vi1(lk, 15), _vi1(lk, 16), _vi2(lk, 17), _vi2(lk, 18), _vi1(lk, 19),
                _vb1(lk, 20), _vb1(lk, 21), _vf2(lk, 22), _vf2(lk, 23), _vf1(lk, 24),
                _vb2(lk, 25), _vi1(lk, 26), _vf1(lk, 27), status)
    return _links_row(k, x, lk, pk, lrow)


def _links_row_py(k, x, lk, pk, lrow) -> bool:
    """:func:`_links_chunk_step`'s part after the links' step (also for the chunk's first
    step, whose links the loop stepped)."""
    status, stats, both = _vi1(lk, 28), _vf1(lk, 27), _vb2(lk, 25)
    if status[3] != 0 and lrow[0] == 0.0:
        return False
    _received_consensus(x, _vf2(pk, 7), _vi1(lk, 19), _vi1(lk, 15), _vb1(lk, 20),
                        _vf2(lk, 22), _vf2(pk, 13))
    lrow[0] = 1.0
    for c in range(4):
        lrow[1 + c] = stats[3 + c]
    for q in range(status[2]):
        lrow[5 + q] = 1.0 if both[q, 0] else 0.0
    return True


def _links_before_py(j, k0, xvs, lk, pk, lrows) -> bool:
    """The links' part of a chunk's step j (from xvs[j]): the links' step and the
    consensus (:func:`_links_chunk_step`; for j = 0 the loop stepped the links: the
    consensus only, :func:`_links_row`); False when the chunk must stop before step j.
    lrows[j, 0] = 1 when the links stepped to k0 + j."""
    if j == 0:
        lrows[0, 0] = 1.0
        return _links_row(k0, xvs[0, 0], lk, pk, lrows[0])
    lrows[j, 0] = 0.0
    if _links_chunk_step(k0 + j, xvs[j, 0], xvs[j, 1], lk, pk, lrows[j]):
        return True
    lrows[j, 0] = 1.0
    return False


# compiled by _compile (inlined into _control_chunk)
_links_chunk_step, _links_row, _links_before = (_links_chunk_step_py, _links_row_py,
                                                _links_before_py)


def _control_chunk(v0, fbs, ibs, bbs, xvs, pk, cut2, dt, h, n_sub, r_max, audit, k0, mprm,
                   rows, world, lk, lrows):
    """Control steps k0, k0 + 1, ... of the simulation loop in one call, each as
    :func:`_control_packed` does it: row j of fbs, ibs and bbs is step k0 + j's three
    blocks (:func:`step_blocks`), from the state xvs[j] to xvs[j + 1] (``audit`` set).
    Stops after a step the loop must finish itself (a callback ran, the state or u is not
    finite, or the audit recorded a touch) or after the last row; returns the steps run.

    For each step it writes the metrics' sample rows[j] (``metrics.SERIES`` order: the
    time, the spreads, the goal distance (mprm = [has a target, its x, its y]), the
    smallest separation and clearance as ``MetricsTracker.observe`` takes them from a
    complete list's evaluation, V, the weight count, the speed extremes, the centre, the
    clamp counts; topology_switched, d0_changed and contact 0) and world[j] = [the
    audit's largest travel, its smallest clearance and separation (inf for none), the
    index of the next substep to run (as :func:`_control_packed` returns it)].

    The clearance is all_obstacle_clearance's value (every UAV-obstacle pair, as the
    metrics take it from a complete list) for a finite state: when obstacle_clearance is
    within obstacle_horizon - r_max the metrics take it instead, and then it is the same
    number (a pair not kept is beyond its UAV's reach, which is at least the horizon).

    lk: a run's links (:data:`LINKS_PACKED`; empty: none), stepped before each step
    (:func:`_links_before`, notes in lrows[j]); it stops before a step whose linked pairs
    change."""
    n = xvs.shape[2]
    links = lk.shape[0] > 0
    po, pp = pk[4 * 1 + 1], pk[4 * 5 + 1]  # oci's and pci's lengths
    o = 2 * n + 2 * po + pp
    ext, pres = _vf1(pk, 19), _vf1(pk, 25)
    tmax, res, mins = _vf1(pk, 49), _vi1(pk, 58), _vf1(pk, 59)
    for j in range(fbs.shape[0]):
        fb, ib = fbs[j], ibs[j]
        if links and not _links_before(j, k0, xvs, lk, pk, lrows):
            return j
        s0 = _control_packed_i(xvs[j, 0], xvs[j, 1], v0, fb, ib, bbs[j], xvs[j + 1], pk, cut2,
                               dt, h, n_sub, r_max, audit)
        clr = fb[o + 16 * n : o + 16 * n + 6]
        cnt = ib[po + 2 * pp : po + 2 * pp + 3]
        r = rows[j]
        r[0] = (k0 + j) * dt
        r[1] = math.sqrt(clr[4])
        r[2] = math.sqrt(clr[5])
        if mprm[0] != 0.0:
            dx = clr[2] - mprm[1]
            dy = clr[3] - mprm[2]
            r[3] = math.sqrt(dx * dx + dy * dy)
        else:
            r[3] = math.nan
        kp = int(pres[1])
        if kp > 0:  # amin(pair_d): nan-propagating
            lo = math.inf
            for p in range(kp):
                c = fb[2 * n + 2 * po + p]
                if lo == lo and (c < lo or c != c):
                    lo = c
            r[4] = lo
        elif pp > 0:  # min_pair_distance
            r[4] = math.sqrt(pres[0])
        else:
            r[4] = math.nan
        r[5] = clr[1]
        r[6] = ext[2]
        r[7] = ext[3]
        r[8] = ext[0]
        r[9] = ext[1]
        r[10] = clr[2]
        r[11] = clr[3]
        r[12] = cnt[0]
        r[13] = cnt[1]
        r[14] = 0.0
        r[15] = 0.0
        r[16] = 0.0
        w = world[j]
        w[0] = tmax[0]
        w[1] = mins[0] if res[0] > 0 else math.inf
        w[2] = mins[1] if res[1] > 0 else math.inf
        w[3] = s0
        if s0 != n_sub or cnt[2] == 0 or res[2] + res[3] > 0:
            return j + 1
    return fbs.shape[0]


def step_blocks(n: int, po: int, pp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fresh output blocks of :func:`_control_packed` for n UAVs, po UAV-obstacle and pp
    UAV pairs: float (speeds, d0 (n each), surf_all, osurf (po each), pd (pp), then eight
    (n, 2) arrays: the five terms, u, the admissible velocity and acceleration, then
    _control_step's clr (6)), int (oi
    (po), pi, pj (pp each), then _control_step's cnt (3)), bool (weight_on,
    heading_clamped, speed_clamped (n each))."""
    return (np.empty(2 * n + 2 * po + pp + 16 * n + 6),
            np.empty(po + 2 * pp + 3, dtype=np.int64), np.empty(3 * n, dtype=bool))


def step_outputs(blocks, n: int, po: int, pp: int, ko: int | None = None,
                 kp: int | None = None) -> tuple:
    """The outputs in :func:`step_blocks`' blocks, as views: (speeds, d0, surf_all, oi,
    osurf, pi, pj, pd, the (8, n, 2) block of the terms, u, velocity and acceleration,
    the (3, n) block of weight_on, heading_clamped, speed_clamped); oi and osurf cut to
    their first ko items, pi, pj and pd to kp (all when None)."""
    fb, ib, bb = blocks
    ko = po if ko is None else ko
    kp = pp if kp is None else kp
    o = 2 * n + 2 * po + pp
    return (fb[0:n], fb[n : 2 * n], fb[2 * n : 2 * n + po], ib[0:ko],
            fb[2 * n + po : 2 * n + po + ko], ib[po : po + kp], ib[po + pp : po + pp + kp],
            fb[o - pp : o - pp + kp], fb[o : o + 16 * n].reshape(8, n, 2), bb.reshape(3, n))


def step_admissible(blocks, n: int) -> tuple:
    """eq. (14)'s outputs in :func:`step_blocks`' blocks, as views: (velocity,
    acceleration, heading_clamped, speed_clamped)."""
    fb, bb = blocks[0], blocks[2]
    o = len(fb) - 6 - 4 * n
    return fb[o : o + 2 * n].reshape(n, 2), fb[o + 2 * n : o + 4 * n].reshape(n, 2), \
        bb[n : 2 * n], bb[2 * n :]


def step_metrics(blocks) -> list[float]:
    """_control_step's clr in :func:`step_blocks`' blocks, as floats: [obstacle_clearance,
    all_obstacle_clearance, centre x, centre y, max |p_i - centre|^2, max |zeta_i -
    mean|^2]."""
    return blocks[0][-6:].tolist()


# _control_packed's constants, in order (the array arguments of _control_step after its
# outputs): their element types and dimensions, checked by pack_arrays
_PACKED = None


def pack_arrays(arrays, prev: tuple | None = None, spec: tuple | None = None) -> np.ndarray:
    """[address, dim 0, dim 1, dim 2] (int64) of each array for :func:`_control_packed`,
    flat: every array C-contiguous with the element type and dimensions of its argument
    (a ValueError otherwise). The caller keeps the arrays alive while it uses the pack.
    prev: (arrays, their pack) of an earlier call, whose rows are taken for the same array
    objects (packed when they were checked; an array's address and shape do not change).
    spec: the arguments' types (default ``_PACKED``, :func:`_control_packed`'s; else e.g.
    ``WORLD_PACKED``, :func:`_world_packed`'s)."""
    spec = _PACKED if spec is None else spec
    if len(arrays) != len(spec):
        raise ValueError(f"{len(arrays)} arrays for {len(spec)} arguments")
    dtypes = {"f": np.float64, "i": np.int64, "j": np.int32, "b": np.bool_}
    out = np.zeros((len(spec), 4), dtype=np.int64)
    old_arrays, old = (None, None) if prev is None else (prev[0], prev[1].reshape(-1, 4))
    for j, (a, sp) in enumerate(zip(arrays, spec)):
        if old_arrays is not None and old_arrays[j] is a:
            out[j] = old[j]
            continue
        if not (isinstance(a, np.ndarray) and a.dtype == dtypes[sp[1]] and a.ndim == int(sp[2])
                and a.flags.c_contiguous and (sp[0] == "r" or a.flags.writeable)):
            raise ValueError(f"argument {j} is not a C-contiguous {sp} array")
        out[j, 0] = a.__array_interface__["data"][0]
        out[j, 1 : 1 + a.ndim] = a.shape
    return out.reshape(-1)


def pack_constants(values, prev: tuple | None = None) -> tuple[np.ndarray, tuple, list]:
    """_control_step's constant and work arguments after its outputs, in order, as
    :func:`_control_packed` takes them: (the arrays' pack, :func:`pack_arrays`; the
    scalars; the arrays packed). prev: an earlier call's result, whose rows are reused
    for the same array objects."""
    if len(values) != len(_CONSTANTS):
        raise ValueError(f"{len(values)} values for {len(_CONSTANTS)} arguments")
    arrays = [a for a, sp in zip(values, _CONSTANTS) if sp not in ("f", "i")]
    scalars = tuple(float(a) if sp == "f" else int(a) for a, sp in zip(values, _CONSTANTS)
                    if sp in ("f", "i"))
    return pack_arrays(arrays, None if prev is None else (prev[2], prev[0])), scalars, arrays


_carray = _ptr_f8 = _ptr_i8 = _ptr_i4 = _ptr_b1 = None  # made by _pointer_helpers


def _vf1_py(pk, j):
    return _carray(_ptr_f8(pk[4 * j]), (pk[4 * j + 1],))


def _vf2_py(pk, j):
    return _carray(_ptr_f8(pk[4 * j]), (pk[4 * j + 1], pk[4 * j + 2]))


def _vf3_py(pk, j):
    return _carray(_ptr_f8(pk[4 * j]), (pk[4 * j + 1], pk[4 * j + 2], pk[4 * j + 3]))


def _vi1_py(pk, j):
    return _carray(_ptr_i8(pk[4 * j]), (pk[4 * j + 1],))


def _vi2_py(pk, j):
    return _carray(_ptr_i8(pk[4 * j]), (pk[4 * j + 1], pk[4 * j + 2]))


def _vj1_py(pk, j):
    return _carray(_ptr_i4(pk[4 * j]), (pk[4 * j + 1],))


def _vb1_py(pk, j):
    return _carray(_ptr_b1(pk[4 * j]), (pk[4 * j + 1],))


def _vb2_py(pk, j):
    return _carray(_ptr_b1(pk[4 * j]), (pk[4 * j + 1], pk[4 * j + 2]))


_vf1, _vf2, _vf3, _vi1, _vi2, _vj1, _vb1, _vb2 = (_vf1_py, _vf2_py, _vf3_py, _vi1_py,
                                                   _vi2_py, _vj1_py, _vb1_py, _vb2_py)
_control_step_i = None


def _pointer_helpers(nb) -> None:
    """The packed arrays' views (an int64 address made a typed pointer, then numba.carray),
    compiled once."""
    g = globals()
    if g["_carray"] is not None:
        return
    t = nb.types

    def pointer(elem):
        ptr_t = t.CPointer(elem)

        @nb.extending.intrinsic
        def make(typingctx, addr):
            def codegen(context, builder, signature, args):
                return builder.inttoptr(args[0], context.get_value_type(ptr_t))
            return ptr_t(t.int64), codegen
        return make

    g["_carray"] = nb.carray
    g["_ptr_f8"], g["_ptr_i8"], g["_ptr_i4"], g["_ptr_b1"] = (
        pointer(t.float64), pointer(t.int64), pointer(t.int32), pointer(t.boolean))
    for name in ("_vf1", "_vf2", "_vf3", "_vi1", "_vi2", "_vj1", "_vb1", "_vb2"):
        g[name] = nb.njit(inline="always", cache=True)(g[name + "_py"])


# argument types of each kernel, in order: r (read) or w (written), then the array's
# element type and dimensions ("f2": float64 2-D, "i1": int64 1-D, "j1": int32 1-D, "b1":
# bool 1-D), or "f" / "i" for a float / int scalar. One signature, compiled once: read
# arrays are typed read-only with any layout, which every array converts to (no new
# compilation for a read-only or strided argument).
_SIGNATURES = {
    "_paper_complete_step": (
        "rf2 rf2 rf2 "  # x, v, v0
        "wf1 wf1 wf1 wi1 wf1 wi1 wi1 wf1 wf2 wf2 wf2 wf2 wf2 wf2 wb1 "  # speeds .. weight_on
        "rf1 ri1 ri1 rf2 rf1 ri1 ri1 f rf2 rf2 rb1 ri1 ri1 rf1 rf2 ri1 ri1 rf1 ri1 "  # dprm .. flg
        "wf1 wf1 wi1 wf2 wf1 wf1 wf2 wf1 wf1 wf1 wf1 wf1 wf2"),  # reach .. dv
}
# _control_step's: the protocol's state and outputs, eq. (14)'s outputs, then the constant
# and work arguments (_CONSTANTS): the protocol's, eq. (14)'s, the world's
_p, _a = _SIGNATURES["_paper_complete_step"].split(), _ADMISSIBLE.split()
_CONSTANTS = tuple(_p[18:] + _a[2:11] + [
    "rf2", "wf2", "ri1", "wj1", "f", "i", "wi1", "wf3", "rf1", "rf1", "wf3", "wf1", "wf1", "rf1",
    "rf2", "rf1", "f", "i", "wi1", "wi1", "wi1", "wi2", "wf2", "wi1", "wf1",
    "ri1", "wj1", "wj1", "rf2"])
_SIGNATURES["_control_step"] = " ".join(_p[:18] + _a[11:] + ["wf3", "wi1", "wf1"]
                                        + list(_CONSTANTS))
# _world_step's: the state and u, eq. (14)'s outputs, xv and cnt, then eq. (14)'s constants
# and the world's (the tail of _CONSTANTS)
_WORLD_CONSTANTS = _CONSTANTS[len(_p) - 18:]
_SIGNATURES["_world_step"] = " ".join(["rf2", "rf2", "rf2"] + _a[11:] + ["wf3", "wi1"]
                                      + list(_WORLD_CONSTANTS))
WORLD_PACKED = tuple(a for a in _WORLD_CONSTANTS if a not in ("f", "i"))  # _world_packed's
WORLD_AUDIT = (18, 27, 28)  # the rows of tmax, res and mins in its pack (_world_packed)
_SIGNATURES["_world_packed"] = "rf2 rf2 rf2 wf3 wb2 wf3 wi1 ri1 f f i f i"
_PACKED = tuple(a for a in _CONSTANTS if a not in ("f", "i"))  # _control_packed's pack
_SIGNATURES["_control_packed"] = "rf2 rf2 rf2 wf1 wi1 wb1 wf3 ri1 f f f i f i"
PAPER_PACKED = _PACKED[:31]  # _paper_packed's: the protocol's constant and work arrays
_SIGNATURES["_paper_packed"] = "rf2 rf2 rf2 wf1 wi1 wb1 ri1 f"
_SIGNATURES["_control_chunk"] = "rf2 wf2 wi2 wb2 wf4 ri1 f f f i f i i rf1 wf2 wf2 ri1 wf2"
# a run's links as _control_chunk takes them: links_step's arguments after k, x, v, with
# n_edges and rebuild left out (the links in force do not change within a chunk)
LINKS_PACKED = tuple(a for j, a in enumerate(_LINKS_SPEC.split()) if j not in (0, 1, 2, 4, 5))
del _p, _a



def _signature(nb, spec: str, ret=None):
    return signature(spec, ret)


def _compile_helpers(nb) -> None:
    """The laws the kernels call, compiled for their one signature each, once
    (``control.terms.typed``, ``core.jit.typed``)."""
    _typed_laws()
    typed(_admissible, _ADMISSIBLE)
    _spatial_law("pair_eval")
    _spatial_law("obstacle_eval")


@cache
def _compile(name: str):
    nb = _numba()
    g = globals()
    _compile_helpers(nb)
    if name == "_control_chunk":
        _pointer_helpers(nb)
        typed(_links_step, _LINKS_SPEC)
        for helper in ("_links_row", "_links_chunk_step", "_links_before"):
            g[helper] = nb.njit(inline="always", cache=True)(g[helper + "_py"])
        g["_control_packed_i"] = _compile("_control_packed")
        return nb.njit(_signature(nb, _SIGNATURES[name], nb.types.int64), cache=True)(g[name])
    if name == "_control_packed":
        _pointer_helpers(nb)
        g["_control_step_i"] = _compile("_control_step")
        return nb.njit(_signature(nb, _SIGNATURES[name], nb.types.int64), cache=True)(g[name])
    if name == "_paper_packed":
        _pointer_helpers(nb)
        g["_paper_complete_i"] = _compile("_paper_complete_step")
        return nb.njit(_signature(nb, _SIGNATURES[name]), cache=True, nogil=True)(g[name])
    if name == "_world_packed":
        _pointer_helpers(nb)
        g["_world_step_i"] = _compile("_world_step")
        return nb.njit(_signature(nb, _SIGNATURES[name], nb.types.int64), cache=True)(g[name])
    if name == "_control_step":
        g["_paper_complete_i"] = _compile("_paper_complete_step")
        g["_world_step_i"] = _compile("_world_step")
    if name in ("_control_step", "_world_step"):
        sig = _signature(nb, _SIGNATURES[name], nb.types.int64)
        return nb.njit(sig, cache=True)(g[name])  # not nogil:
        # the substeps run the world's Python callbacks
    return nb.njit(_signature(nb, _SIGNATURES[name]), cache=True, nogil=True)(g[name])


def paper_complete_kernel():
    """The compiled :func:`_paper_complete_step` (compiled on first use, then cached)."""
    return _compile("_paper_complete_step")


def control_step_kernel():
    """The compiled :func:`_control_packed` (compiled on first use, then cached on disk)."""
    return _compile("_control_packed")


def paper_packed_kernel():
    """The compiled :func:`_paper_packed` (compiled on first use, then cached on disk)."""
    return _compile("_paper_packed")


def world_step_kernel():
    """The compiled :func:`_world_packed` (compiled on first use, then cached on disk)."""
    return _compile("_world_packed")


def control_chunk_kernel():
    """The compiled :func:`_control_chunk` (compiled on first use, then cached on disk)."""
    return _compile("_control_chunk")


def cache_cold() -> bool:
    """Whether numba's on-disk cache lacks one of the kernels (or holds them for another
    source or numba version): the next first use compiles them, ~20 s, instead of loading
    them in ~0.2 s. Reads numba's cache index; compiles nothing."""
    from ..core import engine, jit

    g = globals()
    return jit.cache_cold([g[name] for name in _SIGNATURES]
                          + [f.py_func for f in engine.LAWS]
                          + [_paper_law.py_func, _energy.py_func, _speeds.py_func,
                             _admissible.py_func, _pair_eval.py_func, _obstacle_eval.py_func,
                             _spreads.py_func, _running_step.py_func])
