"""The base station / tag / anchor protocol of thesis chapter 4 as a stochastic model.

Pure: numpy in, numpy out (no I/O). The pseudo-terminal emulator (:mod:`uwbloc.live.emulator`)
turns what this module draws into serial lines; the hardware-statistics stage reads the
statistics back from the log.

One measurement set (thesis 4.1, Fig. 4.4)
------------------------------------------
1. The base station broadcasts wake-up + ID messages every ``wake_period_s`` (10 Hz in the
   thesis' experiments). The tag, asleep since its last set for at least ``sleep_min_s``,
   wakes at the next broadcast; the nodes wake with it, except that with probability
   ``p_no_wake`` none of them does (they missed the wake-up: every blink goes unanswered).
2. After ``wake_s`` the tag polls the nodes of the ID message *in turn*. Per node j:

   - **clean channel**: the exchange (blink, poll, respond, final: DS-TWR) succeeds with
     probability ``p_link[j]`` and takes ``exchange_s``. A failure is either an unanswered
     blink (share ``f_blink``: the tag gives up after RTC **T2**) or an exchange broken after
     the poll (the tag gives up after RTC **T3**). A broken exchange leaves the node in
     *state-poll-transmit* with probability ``p_storm``: it keeps polling (Fig. 4.5) and
     the channel is **stormy** for the following exchanges.
   - **stormy channel**: an exchange succeeds with probability ``q_storm`` (the storming
     node's polls collide with it), else it costs T3; after each exchange the storm ends
     with probability ``p_end`` (the node's count-down looper gives up).
   - a node whose RTC **T1** (its wait for the blink since the wake-up) has run out is asleep
     again: its blink goes unanswered (T2).
3. The tag sends the distance message (``report_s``); the base station prints it; the host
   stamps its arrival (``+ jitter``, uniform in ``[0, jitter_s]``).

RTC times (Table 4.1, ms): T1 = 800, T2 = 30, T3 = 110. The reading of which timer guards
which wait is ours (Fig. 4.4 did not survive the text extraction): T1 the node's wait for
its blink, T2 the tag's wait for a poll after its blink, T3 the tag's wait for the final.

Statistics
----------
Sets are independent given the parameters (everything sleeps between sets), so the number
of valid distances per set has the distribution :func:`expected_obtained_rate` computes
exactly (dynamic programming over node index x channel state x count), and the count of
sets with n valid distances among S sets is Binomial(S, P(n)): the check of a captured log
against the emulator is a per-bin binomial test (:func:`binomial_check`).

Presets (:data:`PRESETS`): ``thesis-after`` and ``thesis-before`` have their failure
parameters fitted (:func:`fit_failures`) to Table 4.4 and their timing chosen so the mean
sampling interval is close to Table 4.2 / Fig. 4.8 (0.675 s after, 2.83 s before); see
docs/live.md for the values they give.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

# Table 4.1 (ms)
RTC_MS = {"T1": 800.0, "T2": 30.0, "T3": 110.0}
# Table 4.4: P(n valid of 5), n = 0..5; sets behind each row (4.3.1: 99 before, 1106 after)
TABLE_4_4 = {"before": (0.155, 0.155, 0.310, 0.075, 0.190, 0.115),
             "after": (0.025, 0.035, 0.025, 0.035, 0.380, 0.500)}
TABLE_4_4_SETS = {"before": 99, "after": 1106}


@dataclass(frozen=True)
class ProtocolParams:
    nodes: tuple[str, ...] = ("0x1", "0x2", "0x3", "0x4", "0x5")
    p_link: tuple[float, ...] | float = 0.95      # clean-channel success per node (or one for all)
    f_blink: float = 0.5                          # share of clean failures that are unanswered blinks
    p_storm: float = 0.2                          # broken exchange -> node keeps polling
    q_storm: float = 0.3                          # success probability during a storm
    p_end: float = 0.3                            # storm ends after an exchange
    p_no_wake: float = 0.0                        # no node woke up for this set
    t1_s: float = RTC_MS["T1"] / 1000
    t2_s: float = RTC_MS["T2"] / 1000
    t3_s: float = RTC_MS["T3"] / 1000
    wake_period_s: float = 0.1
    sleep_min_s: float = 0.25
    wake_s: float = 0.08
    exchange_s: float = 0.030
    report_s: float = 0.02
    jitter_s: float = 0.01

    def links(self) -> np.ndarray:
        n = len(self.nodes)
        p = np.broadcast_to(np.asarray(self.p_link, float), (n,)).copy() if np.ndim(self.p_link) == 0 \
            else np.asarray(self.p_link, float)
        if p.shape != (n,):
            raise ValueError(f"p_link: {p.shape[0]} values for {n} nodes")
        return p

    def validate(self) -> None:
        for k in ("f_blink", "p_storm", "q_storm", "p_end", "p_no_wake"):
            v = getattr(self, k)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{k}: expected a probability in [0, 1], got {v}")
        p = self.links()
        if np.any((p < 0) | (p > 1)):
            raise ValueError("p_link: probabilities must lie in [0, 1]")
        for k in ("t1_s", "t2_s", "t3_s", "wake_period_s", "exchange_s"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k}: expected > 0")
        for k in ("sleep_min_s", "wake_s", "report_s", "jitter_s"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k}: expected >= 0")

    def t1_can_expire(self) -> bool:
        """Whether a node can still be waiting past T1 (then outcomes depend on timing)."""
        worst = self.wake_s + (len(self.nodes) - 1) * max(self.t3_s, self.exchange_s, self.t2_s)
        return worst >= self.t1_s

    def as_dict(self) -> dict:
        d = asdict(self)
        d["nodes"] = list(self.nodes)
        d["p_link"] = [float(x) for x in self.links()]
        return d


@dataclass
class SetDraw:
    """What :func:`draw_sets` returns for S sets of one tag."""

    t_host: np.ndarray            # (S,) host receive time of each set's line (s)
    obtained: np.ndarray          # (S, N) bool: distance obtained
    t_node: np.ndarray            # (S, N) time each exchange ended (s; NaN when not obtained)
    storm_exchanges: int = 0
    extras: dict = field(default_factory=dict)


def draw_sets(p: ProtocolParams, n_sets: int, rng: np.random.Generator, t0: float = 0.0) -> SetDraw:
    """Run the protocol for ``n_sets`` consecutive sets (a Python loop over the N nodes of a set,
    vectorised over sets: the channel state of every set advances node by node)."""
    p.validate()
    N = len(p.nodes)
    S = int(n_sets)
    links = p.links()
    nowake = rng.random(S) < p.p_no_wake
    storm = np.zeros(S, bool)
    t = np.full(S, p.wake_s)               # time since the wake-up broadcast
    ok = np.zeros((S, N), bool)
    t_end = np.full((S, N), np.nan)
    storms = 0
    for j in range(N):
        u = rng.random((S, 3))
        asleep = nowake | (t >= p.t1_s)
        clean_ok = ~storm & (u[:, 0] < links[j])
        storm_ok = storm & (u[:, 0] < p.q_storm)
        success = ~asleep & (clean_ok | storm_ok)
        blink_fail = asleep | (~storm & ~success & (u[:, 1] < p.f_blink))
        broken = ~success & ~blink_fail
        cost = np.where(success, p.exchange_s, np.where(blink_fail, p.t2_s, p.t3_s))
        t = t + cost
        ok[:, j] = success
        t_end[success, j] = t[success]
        storms += int(storm.sum())
        start = ~storm & broken & ~asleep & (u[:, 2] < p.p_storm)
        ends = storm & (u[:, 2] < p.p_end)
        storm = (storm & ~ends) | start
    active = t + p.report_s
    # the tag sleeps at least sleep_min_s, then wakes at the next broadcast tick: set k starts
    # at tick m_k, m_{k+1} = m_k + ceil((active_k + sleep_min_s) / tick)
    tick = p.wake_period_s
    m0 = math.ceil(t0 / tick - 1e-9)
    inc = np.ceil((active + p.sleep_min_s) / tick - 1e-9).astype(np.int64)
    m = m0 + np.concatenate([[0], np.cumsum(inc[:-1])])
    start = m * tick
    jit = rng.random(S) * p.jitter_s
    t_host = start + active + jit
    t_node = start[:, None] + t_end
    return SetDraw(t_host=t_host, obtained=ok, t_node=t_node, storm_exchanges=storms)


def expected_obtained_rate(p: ProtocolParams) -> np.ndarray:
    """Exact ``P(n)``, n = 0..N, of the number of distances obtained in one set.

    Dynamic programming over (node, channel state, count). Requires that T1 cannot expire
    (true for the Table 4.1 timers with N <= 6); otherwise outcomes depend on time and
    ``ValueError`` is raised (estimate by :func:`draw_sets` then)."""
    p.validate()
    if p.t1_can_expire():
        raise ValueError("T1 can expire within a set: the obtained rate depends on timing (use draw_sets)")
    N = len(p.nodes)
    links = p.links()
    # dist[s, c]: probability of channel state s (0 clean, 1 storm) and c obtained so far
    dist = np.zeros((2, N + 1))
    dist[0, 0] = 1.0
    for j in range(N):
        new = np.zeros_like(dist)
        q = links[j]
        fail = 1.0 - q
        broken = fail * (1.0 - p.f_blink)
        # clean
        new[0, 1:] += dist[0, :-1] * q
        new[0, :] += dist[0, :] * (fail - broken * p.p_storm)
        new[1, :] += dist[0, :] * broken * p.p_storm
        # storm: success q_storm, then the storm ends with p_end
        for succ, w in ((1, p.q_storm), (0, 1.0 - p.q_storm)):
            moved = np.zeros(N + 1)
            if succ:
                moved[1:] = dist[1, :-1] * w
            else:
                moved[:] = dist[1, :] * w
            new[0] += moved * p.p_end
            new[1] += moved * (1.0 - p.p_end)
        dist = new
    out = dist.sum(axis=0)
    zero = np.zeros(N + 1)
    zero[0] = 1.0
    return (1.0 - p.p_no_wake) * out + p.p_no_wake * zero


def clopper_pearson(k: np.ndarray, n: int, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact (Clopper-Pearson) two-sided 1 - alpha intervals of binomial proportions k / n."""
    from scipy.stats import beta  # lazy: scipy.stats (~1.4 s); uwbloc emulate imports this module

    k = np.asarray(k, float)
    lo = np.where(k > 0, beta.ppf(alpha / 2, k, n - k + 1), 0.0)
    hi = np.where(k < n, beta.ppf(1 - alpha / 2, k + 1, n - k), 1.0)
    return lo, hi


def binomial_check(counts: np.ndarray, expected: np.ndarray, alpha: float = 0.001) -> dict:
    """Does each observed bin count (sets with n valid distances) agree with ``expected``
    P(n)? Per bin: the expected value lies in the Clopper-Pearson interval of the observed
    proportion at level ``1 - alpha / (N + 1)`` (Bonferroni over the bins)."""
    counts = np.asarray(counts, np.int64)
    S = int(counts.sum())
    a = alpha / len(counts)
    lo, hi = clopper_pearson(counts, S, a)
    inside = (expected >= lo) & (expected <= hi)
    return {"sets": S, "observed": (counts / max(S, 1)).tolist(), "expected": [float(x) for x in expected],
            "ci_low": lo.tolist(), "ci_high": hi.tolist(), "inside": inside.tolist(), "ok": bool(inside.all()),
            "alpha_per_bin": a}


def fit_failures(target: tuple[float, ...], base: ProtocolParams) -> ProtocolParams:
    """Failure parameters (p_link per node, f_blink, p_storm, q_storm, p_end, p_no_wake) whose
    exact P(n) is closest to ``target`` (least squares on the N + 1 probabilities, several
    starts; a small ridge towards the start keeps the over-determined fit well posed)."""
    from scipy.optimize import least_squares  # lazy: scipy.optimize (~0.6 s); uwbloc emulate imports this module

    tgt = np.asarray(target, float)
    N = len(base.nodes)

    def params(z):
        s = 1.0 / (1.0 + np.exp(-z))
        return replace(base, p_link=tuple(float(x) for x in s[:N]), f_blink=float(s[N]), p_storm=float(s[N + 1]),
                       q_storm=float(s[N + 2]), p_end=float(s[N + 3]), p_no_wake=float(s[N + 4]))

    best = None
    rng = np.random.default_rng(0)
    for trial in range(12):
        z0 = np.concatenate([rng.normal(2.0, 1.5, N), rng.normal(0.0, 1.5, 5)])

        def res(z, z0=z0):
            return np.concatenate([expected_obtained_rate(params(z)) - tgt, 1e-3 * (z - z0)])

        r = least_squares(res, z0, method="trf")
        if best is None or r.cost < best.cost:
            best = r
    return params(best.x)


def _preset(**kw) -> ProtocolParams:
    return ProtocolParams(**kw)


# Failure parameters: fit_failures(TABLE_4_4[row], ...) (rounded to 4 digits; the test
# suite checks that they reproduce Table 4.4 within its binomial intervals). Timing: chosen
# by hand so that the mean interval is near Table 4.2 (docs/live.md has the values seen).
PRESETS: dict[str, ProtocolParams] = {
    "thesis-after": _preset(p_link=(0.9715, 0.9171, 0.9876, 0.9837, 0.5875), f_blink=0.3005, p_storm=0.9134,
                            q_storm=0.1397, p_end=0.0813, p_no_wake=0.0168,
                            wake_s=0.05, sleep_min_s=0.38),
    # the system before the improvements: no tuned RTCs (longer waits), a 2.65 s cycle (Fig. 4.2)
    "thesis-before": _preset(p_link=(0.8767, 0.7733, 0.2127, 0.9121, 0.9604), f_blink=0.2667, p_storm=0.8469,
                             q_storm=0.0282, p_end=0.0250, p_no_wake=0.0895,
                             wake_s=0.5, exchange_s=0.15, t1_s=4.0, t2_s=0.3, t3_s=0.6, jitter_s=0.05,
                             sleep_min_s=0.5),
}
