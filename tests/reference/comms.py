"""The links' model in plain Python: the independent reference of
``testbed.core.comms.Links``, written from that module's docstring (the user's contract),
with its own SplitMix64 on Python integers masked to 64 bits (``reference.draws``).

Each directed link (receiver i, sender j) is a dict entry holding a list of messages in
flight, the held message, its Gilbert-Elliott state and its in-force and stale step
counts; a message is a tuple (t_send, arrival, x_j, v_j). No buffers, no rings, no
compiled code.
"""

from __future__ import annotations


import math

from .draws import S_DELAY, S_DROP, S_PHASE, S_STATE, mix, uniform  # noqa: F401

EPS = 1e-9


class Link:
    def __init__(self):
        self.flight = []
        self.held = None  # (t_send, x, v)
        self.bad = False
        self.steps = 0
        self.stale = 0


class ReferenceLinks:
    """Same arguments as Links (comms duck-typed; edge_sets unused: every pair gets its
    state when first in force)."""

    def __init__(self, comms, n, dt, seed, proximity=False):
        self.c, self.d = comms, comms.drop
        self.n, self.dt, self.seed, self.proximity = n, dt, seed, proximity
        period = 1.0 / comms.rate if math.isfinite(comms.rate) else dt
        self.limit = comms.delay_max + period + EPS
        self.links = {}
        self.sent = self.dropped = self.out_of_range = self.delivered = 0
        self.ages = []

    def sends(self, j, k):
        r = self.c.rate
        if r == math.inf:
            return True
        phi = uniform(self.seed, S_PHASE, j, 0) / r

        def count(m):
            return -1.0 if m < 0 else math.floor((m * self.dt + 1e-9 - phi) * r)
        return count(k) > count(k - 1)

    def pairs(self, x, edges):
        if self.proximity:
            r2 = self.c.range * self.c.range
            return sorted((i, j) for i in range(self.n) for j in range(i + 1, self.n)
                          if (x[i][0] - x[j][0]) ** 2 + (x[i][1] - x[j][1]) ** 2 <= r2)
        return sorted({(min(a, b), max(a, b)) for a, b in edges if a != b})

    def lost(self, link, key, k, dist):
        d, s = self.d, self.seed
        if d.model == "gilbert":
            u2 = uniform(s, S_STATE, key, k)
            if not link.bad and u2 < d.good_to_bad:
                link.bad = True
            elif link.bad and u2 < d.bad_to_good:
                link.bad = False
            return uniform(s, S_DROP, key, k) < (d.loss_bad if link.bad else d.loss_good)
        if d.model == "distance":
            q = dist / d.half_loss_range
            return uniform(s, S_DROP, key, k) < 1.0 - 2.0 ** (-(q * q))
        return uniform(s, S_DROP, key, k) < d.p

    def step(self, k, x, v, edges=()):
        """Returns (pairs in force, rows): rows a list of (i, j, has, x, v, age, fresh)
        sorted by (i, j)."""
        t = k * self.dt
        x = [(float(a), float(b)) for a, b in x]
        v = [(float(a), float(b)) for a, b in v]
        pairs = self.pairs(x, [tuple(map(int, e)) for e in edges])
        directed = sorted([(a, b) for a, b in pairs] + [(b, a) for a, b in pairs])
        for i, j in directed:
            link = self.links.setdefault((i, j), Link())
            if not self.sends(j, k):
                continue
            self.sent += 1
            dist = math.sqrt((x[i][0] - x[j][0]) ** 2 + (x[i][1] - x[j][1]) ** 2)
            if not dist <= self.c.range:
                self.out_of_range += 1
                continue
            key = i * self.n + j
            if self.lost(link, key, k, dist):
                self.dropped += 1
                continue
            lo, hi = self.c.delay_min, self.c.delay_max
            delay = lo if lo == hi else lo + (hi - lo) * uniform(self.seed, S_DELAY, key, k)
            link.flight.append((t, t + delay, x[j], v[j]))
        for link in self.links.values():
            keep = []
            for m in link.flight:
                if t >= m[1] - 1e-9:
                    self.delivered += 1
                    if link.held is None or m[0] > link.held[0]:
                        link.held = (m[0], m[2], m[3])
                else:
                    keep.append(m)
            link.flight = keep
        rows = []
        for i, j in directed:
            link = self.links[(i, j)]
            link.steps += 1
            if link.held is None:
                rows.append((i, j, False, (0.0, 0.0), (0.0, 0.0), math.inf, False))
                link.stale += 1
                continue
            age = t - link.held[0]
            fresh = age <= self.limit
            link.stale += not fresh
            self.ages.append(age)
            rows.append((i, j, True, link.held[1], link.held[2], age, fresh))
        return pairs, rows

    def stale_fractions(self):
        return [lk.stale / lk.steps for lk in self.links.values() if lk.steps]
