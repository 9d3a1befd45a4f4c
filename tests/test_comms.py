"""The links' law (testbed.core.comms) against its plain-Python reference
(tests/reference/comms.py) on random cases, and against the model's closed forms: the
perfect exchange, an unreachable range, a fixed delay, the loss fractions of the three drop
models, determinism.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference.comms import ReferenceLinks
from reference.comms import uniform as reference_uniform

from testbed.core import draws
from testbed.core.comms import Links, proximity_pairs
from testbed.spec.model import Comms, Drop

CASES = 1000


def random_comms(rng, dt):
    """A Comms with every feature drawn: rate, delay (none, fixed, uniform), drop model,
    range."""
    rate = math.inf if rng.random() < 0.4 else float(rng.uniform(1.0, 2.0 / dt))
    kind = rng.integers(3)
    lo = 0.0 if kind == 0 else float(rng.uniform(0.0, 0.4))
    hi = lo if kind < 2 else lo + float(rng.uniform(0.0, 0.4))
    model = ("bernoulli", "gilbert", "distance")[rng.integers(3)]
    drop = Drop(model=model, p=float(rng.uniform(0.0, 0.6)),
                good_to_bad=float(rng.uniform(0.0, 0.5)), bad_to_good=float(rng.uniform(0.1, 1.0)),
                loss_good=float(rng.uniform(0.0, 0.2)), loss_bad=float(rng.uniform(0.5, 1.0)),
                half_loss_range=math.inf if rng.random() < 0.3 else float(rng.uniform(2.0, 20.0)))
    reach = math.inf if rng.random() < 0.4 else float(rng.uniform(2.0, 15.0))
    return Comms(delay_min=lo, delay_max=hi, drop=drop, rate=rate, range=reach)


def random_edge_set(rng, n):
    m = rng.integers(0, n * (n - 1) // 2 + 2)
    e = rng.integers(0, n, (m, 2))  # duplicates, both orders and self-loops included
    return e.astype(np.int64)


def trajectory(rng, n, steps, dt, box=20.0):
    x = np.empty((steps, n, 2))
    v = np.empty((steps, n, 2))
    x[0] = rng.uniform(0.0, box, (n, 2))
    v[0] = rng.normal(0.0, 2.0, (n, 2))
    for k in range(1, steps):
        v[k] = v[k - 1] + rng.normal(0.0, 1.0, (n, 2))
        x[k] = x[k - 1] + dt * v[k]
    return x, v


def rows_of(received):
    r = received
    return [(int(r.receiver[q]), int(r.sender[q]), bool(r.has[q]), tuple(r.positions[q]),
             tuple(r.velocities[q]), float(r.age[q]), bool(r.fresh[q]))
            for q in range(len(r.receiver))]


def run_case(seed):
    """One random case flown by Links and by the reference: the differences found."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    dt = float(rng.choice([0.02, 0.05, 0.1]))
    comms = random_comms(rng, dt)
    proximity = rng.random() < 0.25
    sets = [random_edge_set(rng, n) for _ in range(rng.integers(1, 4))]
    steps = int(rng.integers(10, 41))
    switch = np.sort(rng.integers(0, steps, len(sets)))
    x, v = trajectory(rng, n, steps, dt)
    run_seed = int(rng.integers(0, 2**40))
    links = Links(comms, n, dt, run_seed, sets[:1], proximity)
    ref = ReferenceLinks(comms, n, dt, run_seed, proximity)
    current = sets[0]
    for k in range(steps):
        for s, at in enumerate(switch):
            if at == k:
                current = sets[s]
        got = links.step(k, x[k], v[k], current)
        pairs, want = ref.step(k, x[k], v[k], current)
        assert rows_of(got) == want, (seed, k)
        ptr = np.searchsorted(got.receiver, np.arange(n + 1))
        assert np.array_equal(got.ptr, ptr), (seed, k)
        fresh = {(i, j) for i, j, *_, f in want if f}
        delivering = [p for p in pairs if p in fresh and p[::-1] in fresh]
        assert [tuple(p) for p in links.delivering.tolist()] == delivering, (seed, k)
        if proximity:
            assert [tuple(p) for p in links.edges.tolist()] == pairs
    s = links.summary()
    assert (s["comms.sent"], s["comms.dropped"], s["comms.out_of_range"],
            s["comms.delivered"]) == (ref.sent, ref.dropped, ref.out_of_range, ref.delivered), seed
    if ref.ages:
        assert s["comms.age_mean"] == sum(ref.ages) / len(ref.ages)
        assert s["comms.age_max"] == max(ref.ages)
    else:
        assert s["comms.age_mean"] is None
    fr = ref.stale_fractions()
    if fr:
        assert s["comms.stale_fraction"] == pytest.approx(np.mean(fr), rel=1e-12, abs=1e-15)
        assert s["comms.stale_fraction_max"] == max(fr)
    return ref.sent, ref.dropped + ref.out_of_range


def test_the_law_matches_the_reference_on_random_cases():
    sent = lost = 0
    for seed in range(CASES):
        a, b = run_case(seed)
        sent, lost = sent + a, lost + b
    assert sent > 50_000 and 0 < lost < sent  # the cases send, and lose some


def test_the_draws_are_splitmix64_as_the_reference_computes_it():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        key = [int(w) for w in rng.integers(0, 2**62, 4)]
        assert draws.uniform(*key) == reference_uniform(*key)


def line_swarm(n, spacing):
    x = np.zeros((n, 2))
    x[:, 0] = spacing * np.arange(n)
    return x


def chain_edges(n):
    return np.array([(i, i + 1) for i in range(n - 1)], dtype=np.int64)


def test_the_perfect_exchange_gives_the_true_states_at_age_zero():
    n, dt = 8, 0.05
    links = Links(Comms(), n, dt, 0, [chain_edges(n)])
    rng = np.random.default_rng(2)
    e = chain_edges(n)
    for k in range(20):
        x, v = rng.normal(size=(n, 2)) * 10, rng.normal(size=(n, 2))
        r = links.step(k, x, v, e)
        assert len(r.receiver) == 2 * (n - 1)
        assert np.array_equal(r.positions, x[r.sender])
        assert np.array_equal(r.velocities, v[r.sender])
        assert np.all(r.age == 0.0) and r.has.all() and r.fresh.all()
    s = links.summary()
    assert s["comms.sent"] == s["comms.delivered"] == 20 * 2 * (n - 1)
    assert s["comms.stale_fraction_max"] == 0.0
    assert links.scalars()["comms_stale"] == 0.0


@pytest.mark.parametrize("reach, held", [(0.5, False), (1.5, True)])
def test_a_range_shorter_than_every_distance_holds_nothing(reach, held):
    """UAVs 1 m apart; range 0.5 m: every send out of range, every link stale; the
    control, range 1.5 m, holds every link."""
    n = 6
    e = chain_edges(n)
    links = Links(Comms(range=reach), n, 0.05, 0, [e])
    x, v = line_swarm(n, 1.0), np.zeros((n, 2))
    for k in range(10):
        r = links.step(k, x, v, e)
    s = links.summary()
    assert s["comms.sent"] == 10 * 2 * (n - 1)
    if held:
        assert r.has.all() and r.fresh.all() and s["comms.out_of_range"] == 0
        return
    assert not r.has.any() and not r.fresh.any() and np.all(r.age == np.inf)
    assert s["comms.out_of_range"] == s["comms.sent"]
    assert s["comms.delivered"] == s["comms.dropped"] == 0
    assert s["comms.stale_fraction"] == 1.0 and s["comms.age_mean"] is None
    assert links.scalars()["comms_stale"] == 1.0


@pytest.mark.parametrize("rate", [math.inf, 4.0])
def test_a_fixed_delay_is_the_age_in_steady_state(rate):
    """Rate inf: every step's held message is d old. Rate 4 Hz on dt 0.05 (a send every 5
    steps): the age cycles from d to d + 1/r - dt, never below d."""
    n, dt, d = 5, 0.05, 0.2
    e = chain_edges(n)
    links = Links(Comms(delay_min=d, delay_max=d, rate=rate), n, dt, 7, [e])
    ages = []
    for k in range(200):
        r = links.step(k, line_swarm(n, 1.0), np.zeros((n, 2)), e)
        if k >= 40:
            ages.append(r.age.copy())
    ages = np.array(ages)
    assert np.all(np.abs(ages.min(axis=0) - d) <= 1e-12)
    if rate == math.inf:
        assert np.all(np.abs(ages - d) <= 1e-12)
    else:
        assert np.all(ages.max(axis=0) <= d + 1.0 / rate - dt + 1e-12)
        assert np.all(ages.max(axis=0) > d + 0.1)


def fly_static(comms, n, edges, steps, seed=3, spacing=1.0):
    links = Links(comms, n, 0.05, seed, [edges])
    x, v = line_swarm(n, spacing), np.zeros((n, 2))
    for k in range(steps):
        links.step(k, x, v, edges)
    return links


def within_5_sigma(lost, sent, p):
    return abs(lost - sent * p) <= 5.0 * math.sqrt(sent * p * (1.0 - p))


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_bernoulli_drops_are_binomial(p):
    n = 20
    s = fly_static(Comms(drop=Drop(p=p)), n, chain_edges(n), 500).summary()
    assert s["comms.sent"] == 500 * 2 * (n - 1)
    assert within_5_sigma(s["comms.dropped"], s["comms.sent"], p)
    assert not within_5_sigma(s["comms.dropped"], s["comms.sent"], p + 0.05)  # it can fail


def loss_bursts(comms, n, steps):
    """The lengths of runs of consecutive lost messages per directed link (rate inf:
    one message a step; a lost message is a step the held message got no newer)."""
    e = chain_edges(n)
    links = Links(comms, n, 0.05, 11, [e])
    x, v = line_swarm(n, 1.0), np.zeros((n, 2))
    run = None
    bursts = []
    for k in range(steps):
        r = links.step(k, x, v, e)
        lost = ~(r.has & (r.age == 0.0))
        if run is None:
            run = np.zeros(len(lost), dtype=int)
        bursts.extend(run[~lost & (run > 0)].tolist())
        run = np.where(lost, run + 1, 0)
    return np.array(bursts)


def test_gilbert_loss_bursts_have_the_chains_mean_length():
    b2g = 0.25
    comms = Comms(drop=Drop(model="gilbert", good_to_bad=0.05, bad_to_good=b2g,
                            loss_good=0.0, loss_bad=1.0))
    bursts = loss_bursts(comms, 30, 2000)
    mean, sigma = 1.0 / b2g, math.sqrt((1.0 - b2g) / b2g**2 / len(bursts))
    assert len(bursts) > 1000
    assert abs(bursts.mean() - mean) <= 5.0 * sigma
    # the control: Bernoulli losses at the chain's stationary loss rate have bursts of
    # mean 1 / (1 - p), far shorter
    p = 0.05 / (0.05 + b2g)
    control = loss_bursts(Comms(drop=Drop(p=p)), 30, 2000)
    assert abs(control.mean() - mean) > 5.0 * sigma


@pytest.mark.parametrize("spacing, p", [(4.0, 0.5), (2.0, 1.0 - 2.0 ** -0.25),
                                        (8.0, 1.0 - 2.0 ** -4)])
def test_distance_losses_are_half_at_the_half_loss_range(spacing, p):
    n = 20
    comms = Comms(drop=Drop(model="distance", half_loss_range=4.0))
    s = fly_static(comms, n, chain_edges(n), 300, spacing=spacing).summary()
    assert within_5_sigma(s["comms.dropped"], s["comms.sent"], p)


def test_two_links_with_the_same_inputs_agree_and_seeds_differ():
    rng = np.random.default_rng(5)
    n, dt, steps = 12, 0.05, 60
    comms = Comms(delay_min=0.05, delay_max=0.3, drop=Drop(model="gilbert", good_to_bad=0.2,
                  bad_to_good=0.3), rate=7.0, range=12.0)
    x, v = trajectory(rng, n, steps, dt)
    e = random_edge_set(rng, n)

    def fly(seed):
        links = Links(comms, n, dt, seed, [e])
        out = []
        for k in range(steps):
            r = links.step(k, x[k], v[k], e)
            out.append(np.concatenate([r.positions.ravel(), r.velocities.ravel(), r.age,
                                       r.fresh, r.has]))
        return np.concatenate(out), links.summary()

    a, sa = fly(1)
    b, sb = fly(1)
    c, sc = fly(2)
    assert np.array_equal(a, b, equal_nan=True) and sa == sb
    assert not np.array_equal(a, c, equal_nan=True) and sa != sc


def test_a_second_call_of_a_step_and_unchanged_links_reuse_their_objects():
    n = 6
    e = chain_edges(n)
    links = Links(Comms(drop=Drop(p=0.0)), n, 0.05, 0, [e])
    x, v = line_swarm(n, 1.0), np.zeros((n, 2))
    r0 = links.step(0, x, v, e)
    assert links.step(0, x + 1.0, v, e) is r0
    d0 = links.delivering
    r1 = links.step(1, x, v, e)
    assert r1.positions is r0.positions and links.delivering is d0
    assert len(d0) == n - 1
    other = e[:2].copy()
    r2 = links.step(2, x, v, other)
    assert len(r2.receiver) == 4 and links.delivering is not d0


def test_in_flight_messages_arrive_while_a_link_is_out_and_show_when_it_returns():
    """Delay 0.2 s: the link (0, 1) leaves at step 2 and returns at step 10; what it sent
    at steps 0 and 1 arrived meanwhile, so it shows the step-1 message, 0.45 s old."""
    n, dt = 2, 0.05
    on, off = np.array([[0, 1]]), np.empty((0, 2), dtype=np.int64)
    links = Links(Comms(delay_min=0.2, delay_max=0.2), n, dt, 0, [on])
    x = np.array([[0.0, 0.0], [1.0, 0.0]])
    for k in range(10):
        links.step(k, x + k, np.zeros((2, 2)), on if k < 2 else off)
    r = links.step(10, x + 10, np.zeros((2, 2)), on)
    assert r.has.all() and np.allclose(r.age, 0.45, atol=1e-12)
    assert np.array_equal(r.positions, (x + 1)[[1, 0]])
    assert not r.fresh.any()


def test_the_grid_pair_search_finds_the_brute_forces_pairs():
    rng = np.random.default_rng(8)
    for n in (65, 300, 2000):
        x = rng.uniform(0.0, math.sqrt(n) * 3.0, (n, 2))
        reach = 4.0
        out = np.empty((10 * n, 2), dtype=np.int64)
        status = np.zeros(1, dtype=np.int64)
        proximity_pairs(x, reach, out, status)
        d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2)
        i, j = np.nonzero(np.triu(d2 <= reach * reach, 1))
        assert status[0] == len(i) > 0
        assert np.array_equal(out[: len(i)], np.stack([i, j], axis=1))


def test_proximity_above_the_brute_force_size_matches_the_reference():
    rng = np.random.default_rng(9)
    n, dt, steps = 80, 0.05, 15
    comms = Comms(delay_min=0.0, delay_max=0.1, drop=Drop(p=0.2), rate=12.0, range=5.0)
    x, v = trajectory(rng, n, steps, dt, box=40.0)  # a few neighbours each
    links = Links(comms, n, dt, 4, (), True)
    ref = ReferenceLinks(comms, n, dt, 4, True)
    for k in range(steps):
        got = links.step(k, x[k], v[k], None)
        pairs, want = ref.step(k, x[k], v[k])
        assert len(pairs) > n and rows_of(got) == want
