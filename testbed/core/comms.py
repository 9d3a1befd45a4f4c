"""The links' law: what each UAV holds of its neighbours, sent with delay, loss, a rate
and a range (a scenario's ``[comms]`` table).

The model (the user's contract), at control step k, t_k = k dt [s]:

Links. Every undirected edge (i, j) in force gives two directed links, j -> i and
i -> j (receiver first: the link (i, j) carries j's state to i). With ``proximity`` the
edges in force at step k are all pairs with |x_i - x_j| <= range at that step (brute force
up to 64 UAVs or for an infinite range; above, the uniform grid of
``core.spatial.grid_pairs``, cells a little wider than the range). Duplicate edges and
self-loops in an edge list count once and not at all.

Sending. With rate inf every UAV sends at every control step. With a finite rate r [Hz]
UAV j has the phase phi_j = uniform(seed, S_PHASE, j, 0) / r in [0, 1 / r) and sends at the
first control step at or after each time phi_j + m / r, m = 0, 1, ...: it sends at step k
when F_j(k) > F_j(k - 1), F_j(k) = floor((k dt + 1e-9 - phi_j) r), F_j(-1) = -1 (two send
times in one step: one send). A send carries (x_j, v_j, t_k) to each neighbour in force at
step k; each (directed link, send) is one message, counted in ``sent``.

Loss. A message is out of range when |x_i - x_j| > range at the send (counted in
``out_of_range``, not in ``dropped``); else the drop model decides (counted in
``dropped``): "bernoulli", lost when u < p; "gilbert", the link's two-state chain (starting
good) is stepped once per in-range send on that link, first the transition (good -> bad
when u' < good_to_bad, bad -> good when u' < bad_to_good), then the loss, u < loss_good or
loss_bad in the state reached; "distance", lost when u < 1 - 2^(-(d / half_loss_range)^2),
d = |x_i - x_j| at the send. Out-of-range sends do not step the chain.

Draws. Every draw is ``core.draws.uniform(seed, stream, key, k)``: key = i N + j, the
directed link's key (receiver i, sender j), and k the control step of the send (a UAV
sends at most once a step, so (key, k) names one message). Streams: S_DROP for the loss
draw u, S_STATE for the chain's transition u', S_DELAY for the delay.

Delay. delay_min == delay_max: the fixed delay; else delay_min + (delay_max - delay_min) u
(S_DELAY). A message sent at t_k arrives at a = t_k + delay and is received at the first
control step with t >= a - 1e-9 (delay 0: in the step it is sent, before the controller
runs). The receiver holds the newest-sent message received on each link: an older one
arriving later does not replace it (it still counts in ``delivered``).

Links leaving the graph. Messages in flight on a link that leaves the graph (a topology
switch, a link event, out of proximity) still arrive and are held; only links in force
appear in :class:`~testbed.core.state.Received`. A link coming back into force shows what
it holds, with its age (then usually stale). Its chain state persists.

Fresh and stale. A link is fresh at step k when it holds a message of age
t_k - t_send <= delay_max + period + 1e-9 (period = 1 / rate, dt for rate inf); stale
otherwise or with nothing held.

The per-step work (sends, losses, the in-flight rings, arrivals, holding, the Received
rows, the counters, fresh/stale) is one compiled law, :func:`links_step`, over plain arrays
(a compiled chunk of steps may call it in its own kernel); :class:`Links` wraps it. The
messages in flight: with a fixed delay d, time-indexed rings of ceil(d / dt) + 3 entries
(the messages of step k at entry k mod that, of every directed link: a step's messages
arrive together, within ceil(d / dt) + 1 steps); with a drawn delay, per directed link a
circular queue in arrival order of ceil(delay_max min(rate, 1 / dt)) + 3 messages (room
for every message that can be in flight at once: those sent within the last delay_max,
plus the step's own, plus one for the send times' rounding to steps; a step receives
from its first on, while arrived). Per directed link the held message. The pairs' state
is allocated once per pair (doubling its room when a new pair comes), the Received rows
once per layout of the links in force.
"""

from __future__ import annotations

import math

import numpy as np

from . import graph
from .draws import S_DELAY, S_DROP, S_PHASE, S_STATE, uniform
from .jit import law, typed
from .spatial import GRID_CELLS_PER_POINT, GRID_MAX_CELLS, GRID_WIDEN, compiled, grid_pairs
from .state import Received, built

__all__ = ["EPS", "MODELS", "STEP_SPEC", "Links", "links_step", "proximity_pairs"]

EPS = 1e-9  # [s] the tolerance of send and arrival times, and of freshness
MODELS = {"bernoulli": 0, "gilbert": 1, "distance": 2}
BRUTE_MAX = 64  # proximity: brute-force pair search up to this many UAVs
LAMBDA2_EVERY = 5.0  # [s] above BRUTE_MAX UAVs, comms_lambda2 is computed this often

# fp (float parameters): dt, delay_min, delay_max, rate, range, p, good_to_bad,
# bad_to_good, loss_good, loss_bad, half_loss_range, fresh limit [s]
# ip (int parameters): seed, n, drop model, ring size, pair slots (rows of the tables)
# counters: sent, dropped, out_of_range, delivered
# stats: age sum, held count, age max (whole run); this step's age sum, held count,
#        stale count, links in force
# status (written): rows in force L (or -missing pairs), whether ``both[:, 0]`` changed,
# the pairs in force P, whether ``both[:, 1]`` changed
STEP_SPEC = ("i rf2 rf2 ri2 i i ri1 ri1 rf1 ri1 wf3 wb2 wi2 wf2 wb1 wi1 wi1 wi1 wi1 "
              "wi1 wi1 wi1 wi2 wi2 wi1 wb1 wb1 wf2 wf2 wf1 wb2 wi1 wf1 wi1")
_PAIRS_SPEC = "rf2 f wi2 wi1"


@law(inline=True)
def _send_count(k, dt, phi, rate):
    """F_j(k) = floor((k dt + 1e-9 - phi_j) rate), F_j(-1) = -1."""
    if k < 0:
        return -1.0
    return math.floor((k * dt + 1e-9 - phi) * rate)


@law
def _layout(edges, n_edges, n, pkey, pslot, n_slots, recv, send, dslot, pairs, pair_rows,
            ptr):
    """The rows of the links in force: each undirected edge (a, b) of edges[:n_edges]
    (deduplicated, self-loops skipped) gives rows (a <- b) and (b <- a), sorted by
    (receiver, sender), with their directed slot (2 s + (receiver > sender), s the pair's
    slot found in the sorted keys pkey[:n_slots]); pairs (P, 2), a < b, in key order, with
    their two rows; ptr the CSR row pointer. Returns (L, P), or (-missing, 0) when a pair
    has no slot."""
    keys = np.empty(n_edges, dtype=np.int64)
    m = 0
    for e in range(n_edges):
        a, b = edges[e, 0], edges[e, 1]
        if a != b:
            keys[m] = min(a, b) * n + max(a, b)
            m += 1
    keys = np.sort(keys[:m])
    p = 0
    missing = 0
    for e in range(m):
        if e > 0 and keys[e] == keys[e - 1]:
            continue
        q = np.searchsorted(pkey[:n_slots], keys[e])
        if q >= n_slots or pkey[q] != keys[e]:
            missing += 1
            continue
        pairs[p, 0] = keys[e] // n
        pairs[p, 1] = keys[e] % n
        pair_rows[p, 0] = pslot[q]  # the slot, replaced by the rows below
        p += 1
    if missing:
        return -missing, 0
    ptr[:] = 0
    for q in range(p):
        ptr[pairs[q, 0] + 1] += 1
        ptr[pairs[q, 1] + 1] += 1
    for i in range(n):
        ptr[i + 1] += ptr[i]
    fill = ptr[:n].copy()
    # in key order the senders of each receiver arrive sorted: first those below it (as
    # the b of pairs (c, b) in increasing c), then those above (pairs (b, c))
    for q in range(p):  # rows where the receiver is the larger end: sender a < b
        a, b, s = pairs[q, 0], pairs[q, 1], pair_rows[q, 0]
        r = fill[b]
        fill[b] += 1
        recv[r], send[r], dslot[r] = b, a, 2 * s + 1
        pair_rows[q, 1] = r
    for q in range(p):  # then the smaller end: sender b > a
        a, b, s = pairs[q, 0], pairs[q, 1], 2 * pair_rows[q, 0]
        r = fill[a]
        fill[a] += 1
        recv[r], send[r], dslot[r] = a, b, s
        pair_rows[q, 0] = r
    return 2 * p, p


@law(inline=True)
def _fate(seed, key, k, dx, dy, model, bad, reach, no_sqrt, p, good_to_bad, bad_to_good,
          loss_good, loss_bad, half):
    """(fate, bad') of the message of directed link key sent at step k, its ends (dx, dy)
    apart [m]: fate 0 out of range (d > reach, or d nan), 1 dropped by the drop model, 2 on
    its way; bad' the link's chain state after it ("gilbert": stepped once per in-range
    message; bad 1, good 0). no_sqrt: the range test on d^2 (the same at an infinite
    range; the distance is then not needed unless the model is "distance")."""
    d = dx * dx + dy * dy
    if not no_sqrt:
        d = math.sqrt(d)
    if not d <= reach:
        return 0, bad
    if model == 1:
        u2 = uniform(seed, S_STATE, key, k)
        if bad == 0:
            if u2 < good_to_bad:
                bad = 1
        elif u2 < bad_to_good:
            bad = 0
        lost = uniform(seed, S_DROP, key, k) < (loss_bad if bad else loss_good)
    elif model == 2:
        q = d / half
        lost = uniform(seed, S_DROP, key, k) < 1.0 - 2.0 ** (-(q * q))
    else:
        lost = uniform(seed, S_DROP, key, k) < p
    return (1 if lost else 2), bad


@law(inline=True)
def _sends(k, fp, seed, n, sends):
    """sends[j] = 1 when UAV j sends at step k (every step at rate inf)."""
    rate = fp[3]
    for j in range(n):
        if rate == math.inf:
            sends[j] = 1
        else:
            phi = uniform(seed, S_PHASE, j, 0) / rate
            sends[j] = 1 if (_send_count(k, fp[0], phi, rate)
                             > _send_count(k - 1, fp[0], phi, rate)) else 0


@law(inline=True)
def _at(h, c, size):
    """The entry of a ring's c-th message in flight, its first at entry h."""
    e = h + c
    return e - size if e >= size else e


@law(inline=True)
def _send_fixed(k, t, x, v, recv, send, dslot, n_rows, fp, ip, sends, ring_f, ring_v, chain,
                counters):
    """Every message of step k with a fixed delay: counted, lost (out of range, dropped)
    or into the time-indexed rings, entry k mod W of every slot (ring_f[k mod W, ds] =
    [t, t + delay, x_j, v_j], ring_v[k mod W, ds] its flag): each message arrives within
    W - 2 steps of its send, so the entry is free again when step k + W writes it.

    (The per-message work is written out here and in :func:`_send_queued`, with no call
    taking an array: such a call costs its arrays' reference counts on every message.)"""
    seed, n, model = ip[0], ip[1], ip[2]
    reach, delay = fp[4], fp[1]
    no_sqrt = reach == math.inf and model != 2
    e = k % ring_v.shape[0]
    sent = dropped = out = 0
    for r in range(n_rows):
        j = send[r]
        if not sends[j]:
            continue
        i, ds = recv[r], dslot[r]
        sent += 1
        fate, bad = _fate(seed, i * n + j, k, x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], model,
                          chain[ds], reach, no_sqrt, fp[5], fp[6], fp[7], fp[8], fp[9],
                          fp[10])
        chain[ds] = bad
        if fate == 0:
            out += 1
        elif fate == 1:
            dropped += 1
        else:
            ring_f[e, ds, 0] = t
            ring_f[e, ds, 1] = t + delay
            ring_f[e, ds, 2] = x[j, 0]
            ring_f[e, ds, 3] = x[j, 1]
            ring_f[e, ds, 4] = v[j, 0]
            ring_f[e, ds, 5] = v[j, 1]
            ring_v[e, ds] = True
    counters[0] += sent
    counters[1] += dropped
    counters[2] += out


@law(inline=True)
def _send_queued(k, t, x, v, recv, send, dslot, n_rows, fp, ip, sends, ring_f, ring_v,
                 ring_n, chain, counters):
    """Every message of step k with a drawn delay: counted, lost (out of range, dropped)
    or into its slot's ring, a circular queue in arrival order (ring_f[ds, e] = [t,
    arrival, x_j, v_j], ring_n[ds] = [messages in flight, the first's entry]): after every
    message arriving no later; a full ring (it is sized so that none ever is) first loses
    its oldest-sent message."""
    seed, n, model = ip[0], ip[1], ip[2]
    reach, lo, hi = fp[4], fp[1], fp[2]
    no_sqrt = reach == math.inf and model != 2
    size = ring_v.shape[1]
    sent = dropped = out = 0
    for r in range(n_rows):
        j = send[r]
        if not sends[j]:
            continue
        i, ds = recv[r], dslot[r]
        sent += 1
        key = i * n + j
        fate, bad = _fate(seed, key, k, x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], model,
                          chain[ds], reach, no_sqrt, fp[5], fp[6], fp[7], fp[8], fp[9],
                          fp[10])
        chain[ds] = bad
        if fate < 2:
            out += fate == 0
            dropped += fate == 1
            continue
        arrival = t + (lo + (hi - lo) * uniform(seed, S_DELAY, key, k))
        m, h = ring_n[ds, 0], ring_n[ds, 1]
        if m == size:  # full: the oldest-sent message out
            q = 0
            for c in range(1, m):
                if ring_f[ds, _at(h, c, size), 0] < ring_f[ds, _at(h, q, size), 0]:
                    q = c
            for c in range(q, m - 1):
                src, dst = _at(h, c + 1, size), _at(h, c, size)
                for f in range(6):
                    ring_f[ds, dst, f] = ring_f[ds, src, f]
            m -= 1
        c = m  # after every message arriving no later
        while c > 0 and ring_f[ds, _at(h, c - 1, size), 1] > arrival:
            src, dst = _at(h, c - 1, size), _at(h, c, size)
            for f in range(6):
                ring_f[ds, dst, f] = ring_f[ds, src, f]
            c -= 1
        e = _at(h, c, size)
        ring_f[ds, e, 0] = t
        ring_f[ds, e, 1] = arrival
        ring_f[ds, e, 2] = x[j, 0]
        ring_f[ds, e, 3] = x[j, 1]
        ring_f[ds, e, 4] = v[j, 0]
        ring_f[ds, e, 5] = v[j, 1]
        ring_v[ds, _at(h, m, size)] = True
        ring_n[ds, 0] = m + 1
    counters[0] += sent
    counters[1] += dropped
    counters[2] += out


@law(inline=True)
def _arrive(t, n_dslots, ring_f, ring_v, ring_n, held_f, held_has, counters):
    """Every message in flight on any link (in force or not) with arrival <= t + 1e-9
    received: out of the ring, held when sent after the held one. A ring is in arrival
    order: its messages are received from the first on, while arrived."""
    size = ring_v.shape[1]
    got = 0
    for ds in range(n_dslots):
        m = ring_n[ds, 0]
        if m == 0:
            continue
        e = ring_n[ds, 1]
        while m > 0 and t >= ring_f[ds, e, 1] - 1e-9:
            ring_v[ds, e] = False
            got += 1
            m -= 1
            if not held_has[ds] or ring_f[ds, e, 0] > held_f[ds, 0]:
                held_has[ds] = True
                held_f[ds, 0] = ring_f[ds, e, 0]
                held_f[ds, 1] = ring_f[ds, e, 2]
                held_f[ds, 2] = ring_f[ds, e, 3]
                held_f[ds, 3] = ring_f[ds, e, 4]
                held_f[ds, 4] = ring_f[ds, e, 5]
            e += 1
            if e == size:
                e = 0
        ring_n[ds, 0] = m
        ring_n[ds, 1] = e
    counters[3] += got


@law(inline=True)
def _arrive_fixed(k, t, n_dslots, dt, delay, ring_f, ring_v, held_f, held_has, counters,
                  status):
    """With a fixed delay: the messages of every send step k' from status[4] (the first
    whose messages have not all arrived) on, up to k, while arrived at t (t >= k' dt +
    delay - 1e-9; the messages of a step arrive together), received on every slot (in
    force or not): out of the ring, held when sent after the held one."""
    size = ring_v.shape[0]
    got = 0
    kn = max(status[4], k - size + 1)  # (the entries of older steps are those of these)
    while kn <= k and t >= (kn * dt + delay) - 1e-9:
        e = kn % size
        for ds in range(n_dslots):
            if ring_v[e, ds]:
                ring_v[e, ds] = False
                got += 1
                if not held_has[ds] or ring_f[e, ds, 0] > held_f[ds, 0]:
                    held_has[ds] = True
                    held_f[ds, 0] = ring_f[e, ds, 0]
                    held_f[ds, 1] = ring_f[e, ds, 2]
                    held_f[ds, 2] = ring_f[e, ds, 3]
                    held_f[ds, 3] = ring_f[e, ds, 4]
                    held_f[ds, 4] = ring_f[e, ds, 5]
        kn += 1
    status[4] = kn
    counters[3] += got


@law(inline=True)
def _fill(t, dslot, n_rows, limit, held_f, held_has, link_steps, link_stale, out_has,
          out_fresh, out_x, out_v, out_age, stats):
    """The Received rows of the links in force from their held messages; the statistics
    (the whole run's age sum in row order, as one running sum)."""
    age_sum, held, age_max = stats[0], stats[1], stats[2]
    step_sum = 0.0
    step_held = 0.0
    stale = 0.0
    for r in range(n_rows):
        ds = dslot[r]
        link_steps[ds] += 1
        fresh = False
        has = held_has[ds]
        if has:
            age = t - held_f[ds, 0]
            out_x[r, 0], out_x[r, 1] = held_f[ds, 1], held_f[ds, 2]
            out_v[r, 0], out_v[r, 1] = held_f[ds, 3], held_f[ds, 4]
            out_age[r] = age
            fresh = age <= limit
            age_sum += age
            held += 1.0
            age_max = max(age_max, age)
            step_sum += age
            step_held += 1.0
        else:
            out_x[r, 0], out_x[r, 1] = 0.0, 0.0
            out_v[r, 0], out_v[r, 1] = 0.0, 0.0
            out_age[r] = math.inf
        out_has[r] = has
        out_fresh[r] = fresh
        if not fresh:
            link_stale[ds] += 1
            stale += 1.0
    stats[0], stats[1], stats[2] = age_sum, held, age_max
    stats[3], stats[4], stats[5], stats[6] = step_sum, step_held, stale, n_rows


@law
def links_step(k, x, v, edges, n_edges, rebuild, pkey, pslot, fp, ip, ring_f, ring_v,
               ring_n, held_f, held_has, chain, link_steps, link_stale, sends, recv, send,
               dslot, pairs, pair_rows, ptr, out_has, out_fresh, out_x, out_v, out_age, both,
               counters, stats, status):
    """Control step k of the links (the module's model): with ``rebuild``, the rows of
    edges[:n_edges] first (:func:`_layout`; status[0] = -missing, nothing else done, when
    a pair has no slot in pkey/pslot); then the sends of step k with their losses into the
    rings, the arrivals at t_k = k dt on every link, and the Received rows of the links in
    force (out_*), the counters and the statistics. status[0] = L rows in force,
    status[1] = 1 when ``both[:, 0]`` (per pair: fresh in both directions) changed,
    status[2] = the pairs in force P, status[3] = 1 when ``both[:, 1]`` (per pair: a
    message held in both directions) changed. status[0] and status[2] carry the layout to
    the next call (a call without ``rebuild`` flies the rows of the last), status[4] the
    first send step whose messages have not all arrived (fixed delay: :func:`_arrive_fixed`).
    The rings: a fixed delay's time-indexed (:func:`_send_fixed`), else a queue per slot
    in arrival order (:func:`_send_queued`, :func:`_arrive`)."""
    n = ip[1]
    if rebuild:
        nr, np_ = _layout(edges, n_edges, n, pkey, pslot, ip[4], recv, send, dslot, pairs,
                          pair_rows, ptr)
        if nr < 0:
            status[0] = nr
            return
        status[0] = nr
        status[2] = np_
    n_rows = status[0]
    t = k * fp[0]
    _sends(k, fp, ip[0], n, sends)
    if fp[1] == fp[2]:  # (the arrivals of earlier steps first: their entries free)
        _arrive_fixed(k - 1, t, 2 * ip[4], fp[0], fp[1], ring_f, ring_v, held_f, held_has,
                      counters, status)
        _send_fixed(k, t, x, v, recv, send, dslot, n_rows, fp, ip, sends, ring_f, ring_v,
                    chain, counters)
        _arrive_fixed(k, t, 2 * ip[4], fp[0], fp[1], ring_f, ring_v, held_f, held_has,
                      counters, status)
    else:
        _send_queued(k, t, x, v, recv, send, dslot, n_rows, fp, ip, sends, ring_f, ring_v,
                     ring_n, chain, counters)
        _arrive(t, 2 * ip[4], ring_f, ring_v, ring_n, held_f, held_has, counters)
    _fill(t, dslot, n_rows, fp[11], held_f, held_has, link_steps, link_stale, out_has,
          out_fresh, out_x, out_v, out_age, stats)
    changed = 1 if rebuild else 0
    linked = changed
    for q in range(status[2]):
        r0, r1 = pair_rows[q, 0], pair_rows[q, 1]
        b = out_fresh[r0] and out_fresh[r1]
        if b != both[q, 0]:
            both[q, 0] = b
            changed = 1
        h = out_has[r0] and out_has[r1]
        if h != both[q, 1]:
            both[q, 1] = h
            linked = 1
    status[1] = changed
    status[3] = linked


@law
def proximity_pairs(x, reach, out, status):
    """The pairs (i, j), i < j, with |x_i - x_j|^2 <= reach^2, in canonical order (by i,
    then j), into out; status[0] = their count (-count when out is too short: nothing
    written). Brute force up to BRUTE_MAX UAVs, for an infinite reach or non-finite
    positions (a nan distance is no pair), else the grid of ``core.spatial.grid_pairs``
    (the brute force when the grid would need too many cells)."""
    n = x.shape[0]
    r2 = reach * reach
    finite = True
    for i in range(n):
        finite = finite and math.isfinite(x[i, 0]) and math.isfinite(x[i, 1])
    if n > BRUTE_MAX and finite and math.isfinite(reach) and reach > 0.0:
        gs = np.empty(1, dtype=np.int64)
        gi, gj = grid_pairs(x, r2, reach * (1.0 + GRID_WIDEN),
                            float(min(GRID_CELLS_PER_POINT * n + 64, GRID_MAX_CELLS)), gs)
        if gs[0]:
            c = gi.shape[0]
            if c > out.shape[0]:
                status[0] = -c
                return
            for p in range(c):
                out[p, 0] = gi[p]
                out[p, 1] = gj[p]
            status[0] = c
            return
    c = 0
    for i in range(n):
        for j in range(i + 1, n):
            dx = x[i, 0] - x[j, 0]
            dy = x[i, 1] - x[j, 1]
            if dx * dx + dy * dy <= r2:
                if c < out.shape[0]:
                    out[c, 0] = i
                    out[c, 1] = j
                c += 1
    status[0] = c if c <= out.shape[0] else -c


def _param(comms, dt: float) -> tuple[np.ndarray, int, int]:
    """(fp, drop model code, ring size) of a Comms (duck-typed: its fields): a fixed
    delay's rings are time-indexed, an entry per step a message may be in flight."""
    d = comms.drop
    rate = float(comms.rate)
    period = 1.0 / rate if math.isfinite(rate) else dt
    dmax = float(comms.delay_max)
    fp = np.array([dt, float(comms.delay_min), dmax, rate, float(comms.range), float(d.p),
                   float(d.good_to_bad), float(d.bad_to_good), float(d.loss_good),
                   float(d.loss_bad), float(d.half_loss_range), dmax + period + EPS])
    if d.model not in MODELS:
        raise ValueError(f"comms.drop.model: {d.model!r} is not one of {sorted(MODELS)}")
    if dmax == float(comms.delay_min):  # time-indexed: an entry per step in flight
        ring = math.ceil(dmax / dt + EPS) + 3
    else:
        ring = math.ceil(dmax * min(rate, 1.0 / dt) + EPS) + 3
    return fp, MODELS[d.model], ring


def _pair_keys(edges: np.ndarray, n: int) -> np.ndarray:
    """The sorted distinct keys min(a, b) n + max(a, b) of an (E, 2) edge array (no
    self-loops)."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1]))


class Links:
    """The links of one run (the module's model): ``step(k, x, v, edges)`` once per control
    step, in increasing k.

    comms: a ``Comms`` (its fields delay_min, delay_max, drop.model / p / good_to_bad /
    bad_to_good / loss_good / loss_bad / half_loss_range, rate [Hz], range [m]); n UAVs;
    dt [s] the control step; seed the run's seed (the draws' key). edge_sets: the (E, 2)
    int edge arrays the run may put in force (their pairs get their state at once; a pair
    met later, by :meth:`add` or in ``step``'s edges, gets it then); ignored with
    proximity (the pairs found get it when first found).

    After ``step``: ``edges``, the undirected edges in force (as given; proximity: the
    pairs found, (P, 2), i < j, canonical order), ``delivering``, the (D, 2) pairs (i < j)
    fresh in both directions, and ``linked``, those holding a message in both directions
    (each the same array object while unchanged). The Received's
    arrays are buffers this object overwrites at the next step (the same objects while the
    links in force are unchanged): copy what must outlive a step.
    """

    def __init__(self, comms, n: int, dt: float, seed: int, edge_sets=(),
                 proximity: bool = False):
        self.n, self.dt, self.proximity = int(n), float(dt), bool(proximity)
        fp, model, ring = _param(comms, self.dt)
        self._fp = fp
        self._ip = np.array([int(seed), self.n, model, ring, 0], dtype=np.int64)
        self._pkey = np.empty(0, dtype=np.int64)
        self._pslot = np.empty(0, dtype=np.int64)
        self._cap = 0
        self._allocate(16)
        self._sends = np.zeros(self.n, dtype=np.int64)
        self._ptr = np.zeros(self.n + 1, dtype=np.int64)
        self._counters = np.zeros(4, dtype=np.int64)
        self._stats = np.zeros(7)
        self._status = np.zeros(5, dtype=np.int64)
        self._found_status = np.zeros(1, dtype=np.int64)
        self._found = np.empty((4 * self.n + 16, 2), dtype=np.int64)
        self._k = None
        self._chunk_arrays = None  # chunk_arrays' last list
        self._edges_in = None
        self._received = None
        self.edges = np.empty((0, 2), dtype=np.int64)
        self._delivering = np.empty((0, 2), dtype=np.int64)
        self._fresh_changed = False  # whether ``both[:, 0]`` may differ from _delivering
        self.linked = self._delivering
        self._lambda2 = (None, -math.inf, 0.0)  # (delivering it is of, at t, value)
        if not self.proximity:
            for e in edge_sets:
                self.add(e)
        typed(links_step, STEP_SPEC)
        if self.proximity:
            compiled("grid_pairs")
            typed(proximity_pairs, _PAIRS_SPEC)

    def _allocate(self, cap: int) -> None:
        """Every per-pair buffer for cap pairs (the state of the first self._cap kept)."""
        old, n, ring = self._cap, self._cap, int(self._ip[3])

        def grown(name, shape, dtype, axis=0):
            a = np.zeros(shape, dtype=dtype)
            if old:
                a[(slice(None),) * axis + (slice(0, 2 * n),)] = getattr(self, name)[
                    (slice(None),) * axis + (slice(0, 2 * n),)]
            setattr(self, name, a)

        if self._fp[1] == self._fp[2]:  # time-indexed: (entry, slot)
            grown("_ring_f", (ring, 2 * cap, 6), float, 1)
            grown("_ring_v", (ring, 2 * cap), bool, 1)
        else:  # a queue per slot: (slot, entry)
            grown("_ring_f", (2 * cap, ring, 6), float)
            grown("_ring_v", (2 * cap, ring), bool)
        for name, shape, dtype in (
                ("_ring_n", (2 * cap, 2), np.int64), ("_held_f", (2 * cap, 5), float),
                ("_held_has", 2 * cap, bool), ("_chain", 2 * cap, np.int64),
                ("_link_steps", 2 * cap, np.int64), ("_link_stale", 2 * cap, np.int64)):
            grown(name, shape, dtype)
        for name, shape, dtype in (
                ("_recv", 2 * cap, np.int64), ("_send", 2 * cap, np.int64),
                ("_dslot", 2 * cap, np.int64), ("_out_has", 2 * cap, bool),
                ("_out_fresh", 2 * cap, bool), ("_out_x", (2 * cap, 2), float),
                ("_out_v", (2 * cap, 2), float), ("_out_age", 2 * cap, float)):
            setattr(self, name, np.zeros(shape, dtype=dtype))
        for name, shape in (("_pairs", (cap, 2)), ("_pair_rows", (cap, 2))):
            setattr(self, name, np.zeros(shape, dtype=np.int64))
        self._both = np.zeros((cap, 2), dtype=bool)
        self._cap = cap
        self._edges_in = None  # the rows must be laid out again

    def add(self, edges) -> None:
        """Give the pairs of an (E, 2) edge array their state (a no-op for known pairs)."""
        keys = _pair_keys(edges, self.n)
        new = np.setdiff1d(keys, self._pkey, assume_unique=True)
        if not len(new):
            return
        count = len(self._pkey)
        if count + len(new) > self._cap:
            self._allocate(max(2 * self._cap, count + len(new)))
        keys = np.concatenate([self._pkey, new])
        slots = np.concatenate([self._pslot, np.arange(count, count + len(new))])
        order = np.argsort(keys, kind="stable")
        self._pkey, self._pslot = keys[order], slots[order]
        self._ip[4] = len(self._pkey)

    def _find(self, x: np.ndarray) -> np.ndarray:
        """The pairs within range now (a view of a buffer overwritten next step)."""
        while True:
            proximity_pairs(x, self._fp[4], self._found, self._found_status)
            c = int(self._found_status[0])
            if c >= 0:
                return self._found[:c]
            self._found = np.empty((2 * -c, 2), dtype=np.int64)

    def step(self, k: int, x, v, edges=None) -> Received:
        """Control step k (t = k dt): the sends, the arrivals, then the Received of the links
        in force (edges: (E, 2) int in force this step, ignored with proximity). A second
        call with the same k returns the same object."""
        if k == self._k:
            return self._received
        x = np.asarray(x, dtype=float)
        v = np.asarray(v, dtype=float)
        if self.proximity:
            e = self._find(x)
            rebuild = (self._edges_in is None or e.shape != self.edges.shape
                       or not np.array_equal(e, self.edges))
            if rebuild:
                e = e.copy()
        else:
            rebuild = edges is not self._edges_in
            e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
            if rebuild and self._edges_in is not None and e.shape == self.edges.shape:
                rebuild = not np.array_equal(e, self.edges)
        self._call(k, x, v, e, rebuild)
        if self._status[0] < 0:  # a pair met for the first time: its state, then the step
            self.add(e)
            self._call(k, x, v, e, rebuild)
        if rebuild:
            self._edges_in = e if self.proximity else edges
            self.edges = e
            self._views()
        return self.stepped(k, bool(self._status[1]), bool(self._status[3]))

    # -- the hooks of a compiled chunk that steps the links itself (testbed.fast)
    def chunk_arrays(self) -> list:
        """:func:`links_step`'s array arguments after (k, x, v), without n_edges and
        rebuild, in order: what a compiled chunk of steps passes it (the links in force of
        the last :meth:`step` unchanged); valid until the next :meth:`step`. The same list
        object while every one of them is the same array."""
        arrays = [self.edges, self._pkey, self._pslot, self._fp, self._ip, self._ring_f,
                  self._ring_v, self._ring_n, self._held_f, self._held_has, self._chain,
                  self._link_steps, self._link_stale, self._sends, self._recv, self._send,
                  self._dslot, self._pairs, self._pair_rows, self._ptr, self._out_has,
                  self._out_fresh, self._out_x, self._out_v, self._out_age, self._both,
                  self._counters, self._stats, self._status]
        last = self._chunk_arrays
        if last is not None and all(a is b for a, b in zip(arrays, last)):
            return last
        self._chunk_arrays = arrays
        return arrays

    @property
    def delivering(self) -> np.ndarray:
        """The (D, 2) pairs in force (i < j) fresh in both directions after the last step
        (found when asked, after a step that may have changed them; the same array object
        while unchanged)."""
        if self._fresh_changed:
            self._delivering = self._pairs_where(0, self._delivering)
            self._fresh_changed = False
        return self._delivering

    @property
    def pairs(self) -> np.ndarray:
        """The pairs (i < j) in force, in the order of the law's per-pair flags."""
        return self._pairs[:int(self._status[2])]

    @property
    def stale_pairs(self) -> np.ndarray:
        """The pairs in force (:attr:`pairs`' order) not fresh in both directions."""
        p = int(self._status[2])
        return self._pairs[:p][~self._both[:p, 0]]

    def stepped(self, k: int, fresh: bool = True, held: bool = True) -> Received:
        """This object after :func:`links_step` ran step k (here, or in a compiled chunk
        on the links in force of the last :meth:`step`): ``linked`` found again (where
        ``held`` says it may have changed; ``delivering`` when next asked, where ``fresh``
        says it may have) and the Received of step k."""
        self._fresh_changed = self._fresh_changed or fresh
        if held:
            self.linked = self._pairs_where(1, self.linked)
        self._k = k
        self._received = built(Received, receiver=self._rows[0], sender=self._rows[1],
                               ptr=self._ptr, has=self._rows[2], positions=self._rows[3],
                               velocities=self._rows[4], age=self._rows[5],
                               fresh=self._rows[6], linked=self.linked)
        return self._received

    def _call(self, k, x, v, e, rebuild) -> None:
        links_step(k, x, v, e, len(e), int(rebuild), self._pkey, self._pslot, self._fp,
                   self._ip, self._ring_f, self._ring_v, self._ring_n, self._held_f,
                   self._held_has, self._chain, self._link_steps, self._link_stale,
                   self._sends, self._recv, self._send, self._dslot, self._pairs,
                   self._pair_rows, self._ptr, self._out_has, self._out_fresh, self._out_x,
                   self._out_v, self._out_age, self._both, self._counters, self._stats,
                   self._status)

    def _views(self) -> None:
        """The Received's arrays: the first L rows of the buffers."""
        m = int(self._status[0])
        self._rows = (self._recv[:m], self._send[:m], self._out_has[:m], self._out_x[:m],
                      self._out_v[:m], self._out_age[:m], self._out_fresh[:m])

    def _pairs_where(self, col: int, old: np.ndarray) -> np.ndarray:
        """The pairs in force with ``both[:, col]`` (fresh, held both ways): ``old`` when
        equal."""
        p = int(self._status[2])
        d = self._pairs[:p][self._both[:p, col]]
        return old if d.shape == old.shape and np.array_equal(d, old) else d

    def summary(self) -> dict:
        """The run's counts of messages, the ages of the held messages of links in force
        (over steps and links) [s], and the stale fractions of the directed links that
        were ever in force (each: the fraction of its in-force steps it was stale); None
        where nothing was held or no link was in force."""
        c, s = self._counters, self._stats
        steps = self._link_steps[:2 * self._cap]
        seen = steps > 0
        frac = self._link_stale[:2 * self._cap][seen] / steps[seen]
        return {
            "comms.sent": int(c[0]), "comms.dropped": int(c[1]),
            "comms.out_of_range": int(c[2]), "comms.delivered": int(c[3]),
            "comms.age_mean": float(s[0] / s[1]) if s[1] else None,
            "comms.age_max": float(s[2]) if s[1] else None,
            "comms.stale_fraction": float(frac.mean()) if len(frac) else None,
            "comms.stale_fraction_max": float(frac.max()) if len(frac) else None,
        }

    def scalars(self) -> dict:
        """This step's comms_age_mean [s] (nan: nothing held), comms_stale (the fraction of
        the directed links in force that are stale; nan: no link in force) and
        comms_lambda2, lambda_2 of the graph of ``delivering`` (computed when it changes
        below BRUTE_MAX UAVs; above, every LAMBDA2_EVERY s of sim time, held between)."""
        s = self._stats
        t = self._k * self.dt
        of, at, value = self._lambda2
        if self.n < BRUTE_MAX:
            if of is not self.delivering:
                value = graph.algebraic_connectivity(self.n, self.delivering)
                self._lambda2 = (self.delivering, t, value)
        elif t - at >= LAMBDA2_EVERY - EPS:
            value = graph.algebraic_connectivity(self.n, self.delivering)
            self._lambda2 = (self.delivering, t, value)
        return {"comms_age_mean": float(s[3] / s[4]) if s[4] else math.nan,
                "comms_stale": float(s[5] / s[6]) if s[6] else math.nan,
                "comms_lambda2": float(value)}
