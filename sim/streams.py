"""Random streams: one per mechanism, and draws that belong to the particles they are for.

Each mechanism draws from its own stream, spawned from the run's seed with
``numpy.random.SeedSequence`` (independent by construction, NumPy's SPEC 7): a change to the
contacts never moves the emitted water. The emitters draw in sequence (they launch in a fixed
order). Every other draw belongs to a particle: a drop's tilted normal at its third contact
of step 812 is a function of (seed, mechanism, step, the drop's id, what is drawn), computed
by a counter-based generator, Philox4x32-10 (Salmon, Moraes, Dror & Shaw 2011, "Parallel
random numbers: as easy as 1, 2, 3"). So no result depends on the order the particles are
stored in: a re-sort of the rows, a thread split or a search policy moves nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.jit import F1, F2, I1, helper, int64, kernel, void

#: The streams, in the order they are spawned from the seed (appending keeps the others).
NAMES = ("scene", "emission", "turbulence", "contacts", "shedding")

#: Philox4x32's multipliers and Weyl key increments (Salmon et al. 2011), as the unsigned
#: 64-bit numbers the kernels compute in (a 32 x 32-bit product fits).
_M0, _M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
_W0, _W1 = np.uint64(0x9E3779B9), np.uint64(0xBB67AE85)
_LOW, _S32 = np.uint64(0xFFFFFFFF), np.uint64(32)
_S16, _S5, _S6, _WORD = np.uint64(16), np.uint64(5), np.uint64(6), np.uint64(0xFFFF)
#: Largest purpose code of a draw (which quantity, of which contact round).
PURPOSES = 1 << 16
#: PTRS attempts before the Poisson sampler settles for the mean (never reached: its
#: acceptance rate is above 85 % for every mean it is used for).
POISSON_ATTEMPTS = 1000
#: Means from which Poisson counts are drawn by transformed rejection rather than inversion.
POISSON_PTRS = 10.0


@helper
def _philox(c0, c1, c2, c3, k0, k1):
    """Philox4x32-10 of the counter (c0, c1, c2, c3) under the key (k0, k1), 32-bit words in
    uint64: ten rounds, the key bumped by the Weyl constants before each round after the
    first (Random123's order)."""
    for r in range(10):
        if r > 0:
            k0 = (k0 + _W0) & _LOW
            k1 = (k1 + _W1) & _LOW
        p0 = _M0 * c0
        p1 = _M1 * c2
        c0, c1, c2, c3 = ((p1 >> _S32) ^ c1 ^ k0) & _LOW, p1 & _LOW, ((p0 >> _S32) ^ c3 ^ k1) & _LOW, p0 & _LOW
    return c0, c1, c2, c3


@helper
def _block(key, particle, step, purpose, block):
    """The four 32-bit words of draw block ``block`` of ``purpose`` for ``particle`` at
    ``step``: the counter is (particle's low and high words, step, purpose << 16 | block)."""
    p = np.uint64(particle)
    c3 = ((np.uint64(purpose) & _WORD) << _S16) | (np.uint64(block) & _WORD)
    return _philox(p & _LOW, (p >> _S32) & _LOW, np.uint64(step) & _LOW, c3, np.uint64(key[0]), np.uint64(key[1]))


@helper
def _unit(high, low):
    """A double in [0, 1) from 53 bits of two 32-bit words."""
    return (float(high >> _S5) * 67108864.0 + float(low >> _S6)) * (1.0 / 9007199254740992.0)


@kernel(void(I1, I1, int64, int64, F2))
def _uniforms(key, particles, step, purpose, out) -> None:
    """``out[k, j]`` uniform in [0, 1): the j-th of ``purpose`` for ``particles[k]``."""
    count = out.shape[1]
    for k in range(len(particles)):
        for j in range(0, count, 2):
            a, b, c, d = _block(key, particles[k], step, purpose, j // 2)
            out[k, j] = _unit(a, b)
            if j + 1 < count:
                out[k, j + 1] = _unit(c, d)


@kernel(void(I1, I1, int64, int64, F2))
def _normals(key, particles, step, purpose, out) -> None:
    """``out[k, j]`` standard normal: Box-Muller of the two uniforms of one block per two."""
    count = out.shape[1]
    for k in range(len(particles)):
        for j in range(0, count, 2):
            a, b, c, d = _block(key, particles[k], step, purpose, j // 2)
            radius = math.sqrt(-2.0 * math.log(1.0 - _unit(a, b)))  # 1 - u in (0, 1]
            angle = 2.0 * math.pi * _unit(c, d)
            out[k, j] = radius * math.cos(angle)
            if j + 1 < count:
                out[k, j + 1] = radius * math.sin(angle)


@kernel(void(I1, I1, int64, int64, F1, I1, I1))
def _poissons(key, particles, step, purpose, mean, cap, out) -> None:
    """``out[k]`` = min(N, ``cap[k]``), N a Poisson count of ``mean[k]``: by inversion of one
    uniform below :data:`POISSON_PTRS` (stopped at the cap), else by Hormann's (1993)
    transformed rejection with squeeze (PTRS), one block per attempt."""
    for k in range(len(particles)):
        lam, most = mean[k], cap[k]
        if not lam > 0 or most <= 0:
            out[k] = 0
            continue
        if lam < POISSON_PTRS:
            a, b, _, _ = _block(key, particles[k], step, purpose, 0)
            u = _unit(a, b)
            n, term = 0, math.exp(-lam)
            total = term
            while u > total and n < most:
                n += 1
                term *= lam / n
                total += term
            out[k] = min(n, most)
            continue
        slam, loglam = math.sqrt(lam), math.log(lam)
        spread = 0.931 + 2.53 * slam
        shift = -0.059 + 0.02483 * spread
        invalpha = 1.1239 + 1.1328 / (spread - 3.4)
        vr = 0.9277 - 3.6224 / (spread - 2.0)
        n = int(lam)
        for attempt in range(POISSON_ATTEMPTS):
            w0, w1, w2, w3 = _block(key, particles[k], step, purpose, attempt)
            u = _unit(w0, w1) - 0.5
            v = _unit(w2, w3)
            us = 0.5 - abs(u)
            candidate = math.floor((2.0 * shift / us + spread) * u + lam + 0.43)
            if us >= 0.07 and v <= vr:
                n = int(candidate)
                break
            if candidate < 0 or (us < 0.013 and v > us):
                continue
            accept = math.log(v) + math.log(invalpha) - math.log(shift / (us * us) + spread)
            if accept <= -lam + candidate * loglam - math.lgamma(candidate + 1.0):
                n = int(candidate)
                break
        out[k] = min(n, most)


@dataclass(frozen=True)
class Keyed:
    """Draws keyed by particle: the same (step, particle id, purpose) gives the same numbers,
    whatever else is drawn and in whatever order. ``key`` (2,) holds the stream's 64-bit
    Philox key as two 32-bit words.

    A purpose is a small integer naming what is drawn (the perturbed normal of a contact
    round, a split's tangent, ...; :func:`purpose`)."""

    key: np.ndarray

    @classmethod
    def of(cls, sequence: np.random.SeedSequence) -> Keyed:
        return cls(sequence.generate_state(2, np.uint32).astype(np.int64))

    def uniform(self, step: int, ids: np.ndarray, purpose: int, count: int = 1) -> np.ndarray:
        """(N, count) uniform in [0, 1) for the particles ``ids`` (N,) at ``step``."""
        out = np.empty((len(ids), count))
        _uniforms(self.key, _ids(ids), int(step), _check(purpose), out)
        return out

    def normal(self, step: int, ids: np.ndarray, purpose: int, count: int = 1) -> np.ndarray:
        """(N, count) standard normal for the particles ``ids`` (N,) at ``step``."""
        out = np.empty((len(ids), count))
        _normals(self.key, _ids(ids), int(step), _check(purpose), out)
        return out

    def poisson(self, step: int, ids: np.ndarray, purpose: int, mean: np.ndarray, cap: np.ndarray) -> np.ndarray:
        """(N,) int64 min(Poisson(``mean``), ``cap``) for the particles ``ids`` (N,) at ``step``:
        a count beyond the cap is never needed (or drawn)."""
        out = np.empty(len(ids), dtype=np.int64)
        means = np.array(np.broadcast_to(np.asarray(mean, dtype=float), (len(ids),)))
        caps = np.array(np.broadcast_to(np.asarray(cap, dtype=np.int64), (len(ids),)))
        _poissons(self.key, _ids(ids), int(step), _check(purpose), means, caps, out)
        return out


def pair_keys(id_a: np.ndarray, id_b: np.ndarray) -> np.ndarray:
    """(P,) 63-bit keys of the unordered pairs of particles (``id_a``, ``id_b``): draws for a
    pair are keyed by them (the same whichever drop is listed first), splitmix64 (Steele, Lea
    & Flood 2014) of the two ids."""
    low = np.minimum(id_a, id_b).astype(np.uint64)
    high = np.maximum(id_a, id_b).astype(np.uint64)
    z = low * np.uint64(0x9E3779B97F4A7C15) + high  # uint64 arithmetic wraps: splitmix64's mixing
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return ((z ^ (z >> np.uint64(31))) >> np.uint64(1)).astype(np.int64)


def purpose(kind: int, index: int = 0) -> int:
    """The purpose code of draw ``kind`` (< 64) in contact round ``index`` (< 1024)."""
    if not (0 <= kind < 64 and 0 <= index < 1024):
        raise ValueError(f"purpose ({kind}, {index}) out of range")
    return kind << 10 | index


def _ids(ids: np.ndarray) -> np.ndarray:
    return np.asarray(ids, dtype=np.int64)


def _check(code: int) -> int:
    if not 0 <= code < PURPOSES:
        raise ValueError(f"purpose {code} out of range [0, {PURPOSES})")
    return int(code)


@dataclass(frozen=True)
class Streams:
    """The step's random streams, one per mechanism.

    Attributes:
        scene: the scene's static randomness, drawn once when the model is built (gusts).
        emission: where, how fast and how large emitters launch drops, and when in the step.
        turbulence: the turbulent air velocities that move the mist (keyed by puff).
        contacts: perturbed normals, splits, and whether slow pairs coalesce or bounce (keyed
            by drop and pair).
        shedding: how many mist puffs water sheds, and their directions and lifetimes (keyed
            by drop and puff).
    """

    scene: np.random.Generator
    emission: np.random.Generator
    turbulence: Keyed
    contacts: Keyed
    shedding: Keyed

    @classmethod
    def from_seed(cls, seed: int | np.random.SeedSequence) -> Streams:
        """Independent streams spawned from ``seed``: the same seed gives the same streams."""
        sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        return cls._of(sequence.spawn(len(NAMES)))

    @classmethod
    def of(cls, rng: np.random.Generator | Streams) -> Streams:
        """``rng`` itself if it is already streams; else streams spawned from the generator
        ``rng``'s seed sequence (each call spawns new ones, without drawing from ``rng``)."""
        if isinstance(rng, Streams):
            return rng
        sequence = rng.bit_generator.seed_seq
        if not isinstance(sequence, np.random.SeedSequence):
            raise TypeError("the generator's bit generator has no SeedSequence to spawn streams from")
        return cls._of(sequence.spawn(len(NAMES)))

    @classmethod
    def _of(cls, children: list[np.random.SeedSequence]) -> Streams:
        scene, emission, turbulence, contacts, shedding = children
        return cls(
            np.random.default_rng(scene),
            np.random.default_rng(emission),
            Keyed.of(turbulence),
            Keyed.of(contacts),
            Keyed.of(shedding),
        )
