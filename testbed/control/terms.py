"""The paper's terms, each written once and compiled (:func:`testbed.core.jit.law`).

Eqs. (15)-(17) of "Formation Control and Obstacle/Collision Avoidance with Dynamic
Constraints", with the corrections of docs/protocol.md, as plain loops over UAVs, edges,
UAV-obstacle pairs and UAV pairs:

u_i = k1 sum_j a_ij [(xi_j - r_j) - (xi_i - r_i)]        consensus          :func:`consensus`
    + k2_i sum_k F_rep,ik                                 eqs. (6)-(10)      :func:`repulsion`
    + k3 F_att,i                                          eqs. (4)-(5)       :func:`attraction`
    + k4 sum_{j: d_ij <= d_safe} F_ij                     eqs. (11)-(13)     :func:`collision`
    - kv (zeta_i - v0(t))                                 damping            :func:`law_sum`
    + the escape rule's push (protocol.md "Local rules")                     :func:`escape`

:func:`paper_law` computes them all and their sum; :func:`energy` sums V of eq. (20)
(each edge once) from the per-item parts the terms write. The plain loop
(``PaperProtocol``), the apf law (``FieldLaw``) and the compiled whole step of
``testbed.fast.kernels`` run these same functions.

Arithmetic: only +, -, *, /, sqrt, min/max and (for n not 1 or 2) pow, in a fixed order;
1-D sums of V in the order of numpy's pairwise summation (:func:`pairwise_sum`), so a
run's values do not depend on which path computed a step.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np

from ..core import jit
from ..core.jit import law

RHO_MIN = 1e-3  # [m] floor on surface clearance and pair distance inside formulas
COINCIDENT = 1e-6  # [m] below this two UAVs are coincident: fixed direction +-x
COS_AHEAD = math.cos(math.radians(75.0))  # the escape rule's "obstacle ahead" cone

# prm: the law's float parameters, in this order
P_K2, P_ETA, P_N, P_KC, P_DSAFE, P_K4, P_NEG_KV, P_NEG_K1, P_NEG_EPS, P_K3, P_HALF_EPS, \
    P_CAP, P_KAPPA = range(13)
# flg: its int flags, in this order (F_DETECT: a detection range apart from d0;
# F_RHR: the right-hand rule; F_KHATIB: the repulsion without its goal factor d_G^n)
F_USE_GOAL, F_ATT_ALL, F_USE_CSR, F_CAPPED, F_EXACT, F_DETECT, F_RHR, F_KHATIB = range(8)

# The argument types of the laws called from Python, in order: r (read) or w (written),
# then the element type and dimensions ("f2": float64 2-D, "i1": int64 1-D, "b1": bool
# 1-D), or "f" / "i" for a float / int scalar. Read arrays are typed read-only with any
# layout, which every array converts to: one signature each, compiled once (:func:`typed`).
SIGNATURES = {
    "paper_law": "rf2 rf2 rf2 rf2 rb1 ri1 ri1 rf1 rf2 ri1 ri1 rf1 rf1 ri1 rf1 rf2 rf1 ri1 ri1 "
                 "rf1 rf2 rf2 rf1 ri1 wf2 wf2 wf2 wf2 wf2 wf2 wb1 wf1 wf1 wf1 wf1 wf2",
    "energy": "rf1 rf1 rb1 rf1 rf1 rf2 rb1 rf1 ri1 wf1 wf1",
    "speeds": "rf2 rf2 rf2 rf1 f i wf1 wf1 wf1 wf1",
    "escape": "rf2 rf1 f ri1 ri1 rf2 rf1 rf1 rf2 rb1 i i rf1 f wf1 wf1 wb1 wf1 wi1 wf1 wf2",
    "received_consensus": "rf2 rf2 ri1 ri1 rb1 rf2 wf2",
}


@cache
def typed() -> None:
    """The laws of SIGNATURES compiled (or loaded from numba's disk cache) for their one
    signature each, and no other: a call converts its arrays to it."""
    for name, spec in SIGNATURES.items():
        jit.typed(globals()[name], spec)


@law(inline=True)
def unit(x, y, norm):
    """(x, y) / norm, or (0, 0) where norm is 0."""
    if norm > 0.0:
        return x / norm, y / norm
    return 0.0, 0.0


@law(inline=True)
def consensus(x, offsets, ptr, idx, val, cons_in, e0, e1, use_csr, neg_k1, cons, e_edges):
    """Consensus k1 sum_j a_ij [(xi_j - r_j) - (xi_i - r_i)] = (L p) (-k1), p = xi - r
    (eq. 15, L = D - A as CSR rows ptr, idx, val, each row accumulated from 0 in index
    order); with use_csr = 0 the product L p comes in precomputed, cons_in. e_edges: each
    edge's |p_a - p_b|^2 (V's consensus part, eq. 20)."""
    n = x.shape[0]
    if use_csr:
        for i in range(n):
            y0 = 0.0
            y1 = 0.0
            for kk in range(ptr[i], ptr[i + 1]):
                j = idx[kk]
                a = val[kk]
                y0 += a * (x[j, 0] - offsets[j, 0])
                y1 += a * (x[j, 1] - offsets[j, 1])
            cons[i, 0] = y0 * neg_k1
            cons[i, 1] = y1 * neg_k1
    else:
        for i in range(n):
            cons[i, 0] = cons_in[i, 0] * neg_k1
            cons[i, 1] = cons_in[i, 1] * neg_k1
    for m in range(e0.shape[0]):
        a_, b_ = e0[m], e1[m]
        dx = (x[a_, 0] - offsets[a_, 0]) - (x[b_, 0] - offsets[b_, 0])
        dy = (x[a_, 1] - offsets[a_, 1]) - (x[b_, 1] - offsets[b_, 1])
        e_edges[m] = dx * dx + dy * dy


@law
def received_consensus(x, offsets, ptr, sender, has, sent, out):
    """The product L p of eq. (15) on what each UAV knows: out_i = sum over the messages i
    holds of (p_i - p^_j), p_i = xi_i - r_i its own, p^_j = xi^_j - r_j with xi^_j the
    position j sent (``testbed.core.state.Received``: the links of receiver i are rows
    ptr[i]:ptr[i + 1], ``sender`` and ``sent`` per row, ``has`` a message held); each row
    accumulated from 0 in link order. :func:`consensus` takes it as its precomputed
    product (use_csr = 0): a UAV that holds nothing has no consensus term."""
    for i in range(x.shape[0]):
        p0 = x[i, 0] - offsets[i, 0]
        p1 = x[i, 1] - offsets[i, 1]
        y0 = 0.0
        y1 = 0.0
        for kk in range(ptr[i], ptr[i + 1]):
            if has[kk]:
                j = sender[kk]
                y0 += p0 - (sent[kk, 0] - offsets[j, 0])
                y1 += p1 - (sent[kk, 1] - offsets[j, 1])
        out[i, 0] = y0
        out[i, 1] = y1


@law(inline=True)
def attraction(x, goals, att_mask, att_all, neg_eps, k3, half_eps, att, u_att):
    """k3 F_att = k3 (-eps (xi_i - g_i)), eq. (5), into att (zero for UAVs not attracted:
    att_mask); u_att: U_att = (eps/2) |xi_i - g_i|^2, eq. (4)."""
    for i in range(x.shape[0]):
        gx = x[i, 0] - goals[i, 0]
        gy = x[i, 1] - goals[i, 1]
        fx = neg_eps * gx
        fy = neg_eps * gy
        if not att_all and not att_mask[i]:
            fx = 0.0
            fy = 0.0
        att[i, 0] = k3 * fx
        att[i, 1] = k3 * fy
        u_att[i] = half_eps * (gx * gx + gy * gy)


@law(inline=True)
def goal_powers(dg, npow):
    """(d_G^n, d_G^(n-1)) of eqs. (6), (9), (10); d_G^(n-1) at d_G = 0 is its limit (0 for
    n > 1, 1 for n = 1) or 0 (n < 1: the force's direction n_vG is 0 there anyway)."""
    if npow == 2.0:
        return dg * dg, (dg if dg > 0.0 else 0.0)
    if npow == 1.0:
        return dg, 1.0
    if dg > 0.0:
        return dg ** npow, dg ** (npow - 1.0)
    return dg ** npow, 0.0


@law(inline=True)
def repulsion_pair(rx, ry, dist, surf, gx, gy, dp, use_goal, exact, eta, npow):
    """One UAV-obstacle pair's improved repulsion, eqs. (6)-(10): (F_rep x, y, U_rep, F1).

    rx, ry = xi - c, dist = |xi - c|, surf = dist - R (rho = max(surf, RHO_MIN)), gx, gy =
    xi - g (use_goal = 0: no goal, d_G^n = 1, Khatib's field), dp the influence distance.
    a = 1/rho - 1/d0 inside rho < d0, else 0. F_rep = F1 n_ov + F2 n_vG with F1 = eta a
    d_G^n / rho^2 (eq. 9) and F2 = (n/2) eta a^2 d_G^(n-1) (``exact``, the gradient of eq.
    6) or (n/2) eta a d_G^(n-1) (``printed``, eq. 10 as printed)."""
    nx, ny = unit(rx, ry, dist)
    rho = max(surf, RHO_MIN)
    inside = rho < dp
    a = (1.0 / rho - 1.0 / dp) if inside else 0.0
    if use_goal:
        dg = math.sqrt(gx * gx + gy * gy)
        gnx, gny = unit(-gx, -gy, dg)
        dgn, dgn1 = goal_powers(dg, npow)
        f1 = eta * a * dgn / (rho * rho)
        apow = a * a if exact else a
        f2 = 0.5 * npow * eta * apow * dgn1
        ur = 0.5 * eta * a * a * dgn if inside else 0.0
        return nx * f1 + gnx * f2, ny * f1 + gny * f2, ur, f1
    f1 = eta * a / (rho * rho)
    ur = 0.5 * eta * a * a if inside else 0.0
    return nx * f1, ny * f1, ur, f1


@law(inline=True)
def repulsion(x, goals, d0, detect, oi, surf, orel, odist, use_goal, capped, exact, detecting,
              prm, weight_on, rep, u_rep):
    """The obstacles' k2_i sum_k F_rep,ik (eqs. 6-10 and Remark 2) into rep, on the listed
    UAV-obstacle pairs (oi: the UAV; surf, orel = xi - c, odist = |orel|). Each pair's d0
    is its UAV's d0 (capped: min(d0, cap)). The variable weight: k2_i = k2 while UAV i
    detects an obstacle: some pair with surf <= detect_i (``detecting``), else every
    listed pair (listed within d0 = the detection distance). weight_on: k2_i > 0;
    u_rep: each pair's k2_i U_rep."""
    k2, eta, npow, cap = prm[P_K2], prm[P_ETA], prm[P_N], prm[P_CAP]
    for i in range(x.shape[0]):
        weight_on[i] = False
        rep[i, 0] = 0.0
        rep[i, 1] = 0.0
    if detecting:
        for p in range(oi.shape[0]):
            if surf[p] <= detect[oi[p]]:
                weight_on[oi[p]] = True
    for p in range(oi.shape[0]):
        i = oi[p]
        if not detecting:
            weight_on[i] = True
        w = k2 if weight_on[i] else 0.0
        dp = d0[i]
        if capped:
            dp = min(dp, cap)
        gx = gy = 0.0
        if use_goal:
            gx = x[i, 0] - goals[i, 0]
            gy = x[i, 1] - goals[i, 1]
        fx, fy, ur, _ = repulsion_pair(orel[p, 0], orel[p, 1], odist[p], surf[p], gx, gy, dp,
                                       use_goal, exact, eta, npow)
        rep[i, 0] += w * fx
        rep[i, 1] += w * fy
        u_rep[p] = w * ur


@law(inline=True)
def collision(v, pi, pj, pair_d, prel, exact, rhr, kc, dsafe, kappa, coll, jsum, u_pair):
    """The UAV pairs' forces F_ij, eqs. (11)-(13), on the pairs sensed within d_safe
    (pi < pj, prel = xi_i - xi_j, pair_d = |prel|): n_ij = prel / d (coincident UAVs:
    +x for i < j), d floored at RHO_MIN, b = 1/d - 1/d_safe inside d_safe, |F_ij| = k b /
    d^2 (``exact``) or k b^2 / d^2 (eq. 12 as printed). The right-hand rule (rhr): a pair
    closing in ((zeta_i - zeta_j) . prel < 0) also gets kappa |F_ij| along perp_right(n_ij)
    (for j: perp_right(n_ji) = -perp_right(n_ij), so both turn right). The sums over i
    into coll, over j into jsum (the caller takes coll - jsum); u_pair: each pair's
    U_ij = (k/2) b^2, eq. (11)."""
    for i in range(coll.shape[0]):
        coll[i, 0] = 0.0
        coll[i, 1] = 0.0
        jsum[i, 0] = 0.0
        jsum[i, 1] = 0.0
    for p in range(pi.shape[0]):
        d = pair_d[p]
        nx, ny = unit(prel[p, 0], prel[p, 1], d)
        if d < COINCIDENT:
            nx = 1.0 if pi[p] < pj[p] else -1.0
            ny = 0.0
        d = max(d, RHO_MIN)
        b = (1.0 / d - 1.0 / dsafe) if d < dsafe else 0.0
        mag = kc * (b if exact else b * b) / (d * d)
        u_pair[p] = 0.5 * kc * b * b
        fx = nx * mag
        fy = ny * mag
        if rhr:
            a_, b_ = pi[p], pj[p]
            if (v[a_, 0] - v[b_, 0]) * prel[p, 0] + (v[a_, 1] - v[b_, 1]) * prel[p, 1] < 0.0:
                s = kappa * mag
                fx = fx + s * ny
                fy = fy + s * -nx
        coll[pi[p], 0] += fx
        coll[pi[p], 1] += fy
        jsum[pj[p], 0] += fx
        jsum[pj[p], 1] += fy


@law(inline=True)
def law_sum(v, v0, use_goal, has_pairs, k4, neg_kv, cons, att, rep, coll, damp, u, dv):
    """coll = k4 (the i sums - the j sums, held in damp), the damping -kv (zeta - v0) into
    damp (dv: zeta - v0; v0 one row for all or one per UAV), and u = the terms summed in
    the order consensus, repulsion, attraction, collision, damping."""
    n = v.shape[0]
    for i in range(n):
        coll[i, 0] = k4 * (coll[i, 0] - damp[i, 0])
        coll[i, 1] = k4 * (coll[i, 1] - damp[i, 1])
        r = i if v0.shape[0] == n else 0
        dx = v[i, 0] - v0[r, 0]
        dy = v[i, 1] - v0[r, 1]
        dv[i, 0] = dx
        dv[i, 1] = dy
        damp[i, 0] = neg_kv * dx
        damp[i, 1] = neg_kv * dy
        ux = cons[i, 0] + rep[i, 0]
        uy = cons[i, 1] + rep[i, 1]
        if use_goal:
            ux += att[i, 0]
            uy += att[i, 1]
        if has_pairs:
            ux += coll[i, 0]
            uy += coll[i, 1]
        u[i, 0] = ux + damp[i, 0]
        u[i, 1] = uy + damp[i, 1]


@law
def speeds(x, v, xp, dprm, cap, motion_on, speeds, d0, reach, ext):
    """The law's step before its neighbour lists: speeds s_i = |zeta_i|, the influence
    distance d0_i = d0_min + k0 s_i (eq. 7; dprm = [d0_min, k0]), reach = min(d0, cap)
    (the clamp; cap inf: d0), ext = [min speed, max speed, with motion_on the largest
    motion sqrt(max |x_i - xp_i|^2) since xp], the extremes nan-propagating."""
    d0_min, k0 = dprm[0], dprm[1]
    lo = math.inf
    hi = -math.inf
    for i in range(v.shape[0]):
        sp = math.sqrt(v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1])
        speeds[i] = sp
        d = d0_min + k0 * sp
        d0[i] = d
        reach[i] = cap if cap < d else d
        if lo == lo and (sp < lo or sp != sp):
            lo = sp
        if hi == hi and (sp > hi or sp != sp):
            hi = sp
    ext[0] = lo
    ext[1] = hi
    if motion_on:
        m = -math.inf
        for i in range(x.shape[0]):
            dx = x[i, 0] - xp[i, 0]
            dy = x[i, 1] - xp[i, 1]
            q = dx * dx + dy * dy
            if m == m and (q > m or q != q):
                m = q
        ext[2] = math.sqrt(m)


@law
def paper_law(x, v, offsets, goals, att_mask, ptr, idx, val, cons_in, e0, e1, d0, detect,
              oi, surf, orel, odist, pi, pj, pair_d, prel, v0, prm, flg,
              cons, att, rep, coll, damp, u, weight_on, e_edges, u_att, u_rep, u_pair, dv):
    """The paper's law, eqs. (15)-(17), on the listed pairs: consensus, attraction (with a
    goal), repulsion, collision, damping and their sum u, each term into its array; prm,
    flg: the float parameters (P_*) and int flags (F_*); detect: the detection range per
    UAV (read with F_DETECT). With F_KHATIB the repulsion has no goal factor (Khatib's
    field, the apf baseline) while the attraction keeps its goal."""
    use_goal, exact = flg[F_USE_GOAL], flg[F_EXACT]
    consensus(x, offsets, ptr, idx, val, cons_in, e0, e1, flg[F_USE_CSR], prm[P_NEG_K1],
              cons, e_edges)
    if use_goal:
        attraction(x, goals, att_mask, flg[F_ATT_ALL], prm[P_NEG_EPS], prm[P_K3],
                   prm[P_HALF_EPS], att, u_att)
    goal_factor = use_goal != 0 and flg[F_KHATIB] == 0
    repulsion(x, goals, d0, detect, oi, surf, orel, odist, goal_factor, flg[F_CAPPED], exact,
              flg[F_DETECT], prm, weight_on, rep, u_rep)
    collision(v, pi, pj, pair_d, prel, exact, flg[F_RHR], prm[P_KC], prm[P_DSAFE],
              prm[P_KAPPA], coll, damp, u_pair)
    law_sum(v, v0, use_goal, pi.shape[0] > 0, prm[P_K4], prm[P_NEG_KV], cons, att, rep, coll,
            damp, u, dv)


@law(inline=True)
def block_sum(a, lo, n):
    """numpy's ``pairwise_sum`` of a[lo:lo + n] for n <= 128: fewer than 8 terms one after
    the other from 0, else 8 accumulators over the multiples of 8, combined as a tree,
    then the rest one after the other."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@law
def pairwise_sum(a, n):
    """a[:n].sum() of a float64 array as numpy's add.reduce of a contiguous 1-D array
    computes it (numpy's ``pairwise_sum``): blocks of up to 128 terms (:func:`block_sum`),
    a longer range split at half its length rounded down to a multiple of 8 and the two
    halves' sums added. The recursion runs on an explicit stack (a compiled recursive
    function and numba's disk cache do not mix)."""
    if n <= 128:
        return block_sum(a, 0, n)
    lo_s = np.empty(64, dtype=np.int64)  # ranges; the depth is below log2(n / 128) + 1
    n_s = np.empty(64, dtype=np.int64)
    stage = np.empty(64, dtype=np.int64)  # 0: neither half summed, 1: the first, 2: both
    vals = np.empty(64)  # sums of finished ranges, in order
    top, nv = 0, 0
    lo_s[0], n_s[0], stage[0] = 0, n, 0
    while top >= 0:
        lo, m = lo_s[top], n_s[top]
        if m <= 128:
            vals[nv] = block_sum(a, lo, m)
            nv += 1
            top -= 1
            continue
        h = m // 2
        h -= h % 8
        if stage[top] == 0:
            stage[top] = 1
            top += 1
            lo_s[top], n_s[top], stage[top] = lo, h, 0
        elif stage[top] == 1:
            stage[top] = 2
            top += 1
            lo_s[top], n_s[top], stage[top] = lo + h, m - h, 0
        else:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
            top -= 1
    return vals[0]


@law
def energy(e_edges, u_att, att_mask, u_rep, u_pair, dv, weight_on, prm, flg, work, ext):
    """ext[2] = V of eq. (20), each edge once: (k1/2) sum_edges |p_a - p_b|^2 + k3 sum
    U_att (attracted UAVs) + sum k2_i U_rep + k4 sum U_ij + (1/2) sum |zeta_i - v0|^2, in
    this order, each sum numpy's pairwise sum (:func:`pairwise_sum`); ext[3] = the number
    of UAVs with k2_i > 0 (0 without obstacle pairs). work: n floats."""
    n = dv.shape[0]
    ko, kp = u_rep.shape[0], u_pair.shape[0]
    total = 0.0
    ne = e_edges.shape[0]
    if ne:
        total += 0.5 * -prm[P_NEG_K1] * pairwise_sum(e_edges, ne)
    if flg[F_USE_GOAL]:
        m = 0
        for i in range(n):
            if flg[F_ATT_ALL] or att_mask[i]:
                work[m] = u_att[i]
                m += 1
        total += prm[P_K3] * pairwise_sum(work, m)
    count = 0
    if ko:
        total += pairwise_sum(u_rep, ko)
        for i in range(n):
            if weight_on[i]:
                count += 1
    if kp:
        total += prm[P_K4] * pairwise_sum(u_pair, kp)
    for i in range(n):
        work[i] = dv[i, 0] * dv[i, 0] + dv[i, 1] * dv[i, 1]
    total += 0.5 * pairwise_sum(work, n)
    ext[2] = total
    ext[3] = count


@law(inline=True)
def release(t, escaping, clear_since):
    """The escape rule's release: a UAV escaping with no obstacle ahead for >= 2 s stops."""
    for i in range(escaping.shape[0]):
        if escaping[i] and t - clear_since[i] >= 2.0:
            escaping[i] = False
            clear_since[i] = math.inf


@law(inline=True)
def obstacle_ahead(x, oi, ok, centers, radii, d0, goals, weight_on, capped, prm, best, best_f1):
    """The escape rule's obstacle ahead of each UAV i: best[i] the pair, best_f1[i] its F1
    (eq. 9), of the pairs ahead (-n_ov . n_vG > cos 75 deg, k2_i > 0) the one with the
    largest F1 (of equal ones, the last); best_f1 = -1 where none is ahead."""
    n = x.shape[0]
    k2, eta, npow, cap = prm[P_K2], prm[P_ETA], prm[P_N], prm[P_CAP]
    for i in range(n):
        best[i] = -1
        best_f1[i] = -1.0
    for p in range(oi.shape[0]):
        i, k = oi[p], ok[p]
        rx = x[i, 0] - centers[k, 0]
        ry = x[i, 1] - centers[k, 1]
        dist = math.sqrt(rx * rx + ry * ry)
        gx = x[i, 0] - goals[i, 0]
        gy = x[i, 1] - goals[i, 1]
        dg = math.sqrt(gx * gx + gy * gy)
        dot = (rx / max(dist, 1e-12)) * (-gx / max(dg, 1e-12)) \
            + (ry / max(dist, 1e-12)) * (-gy / max(dg, 1e-12))
        dp = min(d0[i], cap) if capped else d0[i]
        f1 = repulsion_pair(rx, ry, dist, dist - radii[k], gx, gy, dp, True, True, eta,
                            npow)[3]
        score = f1 if (-dot > COS_AHEAD and weight_on[i] and k2 > 0.0) else -1.0
        if score >= best_f1[i]:
            best[i] = p
            best_f1[i] = score


@law
def escape(x, speeds, t, oi, ok, centers, radii, d0, goals, weight_on, use_goal, capped, prm,
           k_escape, slow_since, clear_since, escaping, sigma, best, best_f1, out):
    """The escape rule (protocol.md "Local rules") into out, its timers (slow_since,
    clear_since [s]), flags and sides (escaping, sigma) updated in place for time t [s].

    A UAV slower than 0.5 m/s for >= 2 s, > 2 m from its goal, with an obstacle ahead
    (-n_ov . n_vG > cos 75 deg, on a pair with k2_i > 0) starts to escape round the one
    ahead with the largest F1 (eq. 9; of equal ones, the last pair), on the side sigma =
    sign(n_ov x (g - c)) fixed at its start, and adds k_escape F1 sigma perp(n_ov),
    perp(x, y) = (-y, x); released 2 s after no obstacle is ahead. Without pairs only the
    release runs; without a goal nothing. best, best_f1: n work values."""
    n = x.shape[0]
    for i in range(n):
        out[i, 0] = 0.0
        out[i, 1] = 0.0
    if oi.shape[0] == 0:
        for i in range(n):
            if escaping[i] and not clear_since[i] < math.inf:
                clear_since[i] = t
        release(t, escaping, clear_since)
        return
    if not use_goal:
        return
    obstacle_ahead(x, oi, ok, centers, radii, d0, goals, weight_on, capped, prm, best, best_f1)
    for i in range(n):
        ahead = best_f1[i] >= 0.0
        gx = goals[i, 0] - x[i, 0]
        gy = goals[i, 1] - x[i, 1]
        if speeds[i] < 0.5 and math.sqrt(gx * gx + gy * gy) > 2.0:
            if not slow_since[i] < math.inf:
                slow_since[i] = t
        else:
            slow_since[i] = math.inf
        p = best[i]
        k = 0
        nx = ny = 0.0
        if p >= 0:
            k = ok[p]
            rx = x[i, 0] - centers[k, 0]
            ry = x[i, 1] - centers[k, 1]
            dist = max(math.sqrt(rx * rx + ry * ry), 1e-12)
            nx, ny = rx / dist, ry / dist
        if ahead and not escaping[i] and t - slow_since[i] >= 2.0:
            tx = goals[i, 0] - centers[k, 0]
            ty = goals[i, 1] - centers[k, 1]
            sigma[i] = -1.0 if nx * ty - ny * tx < 0.0 else 1.0
            escaping[i] = True
        if escaping[i] and ahead:
            clear_since[i] = math.inf
        elif escaping[i] and not clear_since[i] < math.inf:
            clear_since[i] = t
    release(t, escaping, clear_since)
    for i in range(n):
        if escaping[i] and best_f1[i] >= 0.0:
            s = k_escape * best_f1[i] * sigma[i]
            k = ok[best[i]]
            rx = x[i, 0] - centers[k, 0]
            ry = x[i, 1] - centers[k, 1]
            dist = max(math.sqrt(rx * rx + ry * ry), 1e-12)
            out[i, 0] = s * -(ry / dist)
            out[i, 1] = s * (rx / dist)
