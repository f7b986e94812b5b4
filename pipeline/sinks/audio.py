"""Audio sink: ``impacts.wav``, the sound of water striking solids and of the bubbles it traps.

Impacts on solids: each is a short burst of band-passed noise at its simulation time: the band
is centred on the Minnaert pitch of the drop (:func:`minnaert_frequency`), the amplitude grows
with the impact energy, and the burst is panned left-right by the impact's x position in the
scene. Bursts are summed per band by FFT convolution of an impulse train with a few noise
templates, so a million impacts cost a few convolutions. The band-pass is the classic
Butterworth design, built here in a few lines (the analogue prototype, moved to the band and
through the bilinear transform; Oppenheim & Schafer, *Discrete-Time Signal Processing*, 7.1)
and run as two second-order sections, rather than imported from ``scipy.signal``, whose
import alone (about 0.8 s, it loads ``scipy.stats``) would cost a short run more than its
whole sound.

Bubbles under pools: a drop entering a pool makes no noise burst; its sound is the bubbles it
traps (``events.bubbles``). Each bubble of radius a rings from its birth at its Minnaert (1933,
"On musical air-bubbles and the sounds of running water", Phil. Mag. 16) frequency
f0 = sqrt(3 gamma p0 / rho) / (2 pi a) (gamma = 1.4, p0 = 101325 Pa, rho the scene's water
density: about 3.29 m/s / a), as van den Doel (2005, "Physically based models for liquid
sounds", ACM Trans. Applied Perception 2(4)) models it: p(t) = A sin(phi(t)) e^(-d t) with the
damping d = 0.13 / a + 0.0072 a^(-3/2) (1/s, a in m), the pitch rising as the bubble nears the
surface, f(t) = f0 (1 + sigma t), sigma = xi d, xi = 0.1, and A = 0.1 gain (a / 2 mm)^(3/2), so
a 2 mm bubble rings as loud as a 2 mm drop striking a rock at 5 m/s bursts. f(t) is taken as
the instantaneous frequency, phi(t) = 2 pi f0 (t + sigma t^2 / 2) (the pitch one hears is
f(t); reading van den Doel's sin(2 pi f(t) t) literally would glide twice as fast). A bubble
rings until e^(-d t) < 1e-3 (7 / d: 20 ms for 1 mm), and not above 95 % of Nyquist (a bubble
smaller than about 0.14 mm is inaudible at 48 kHz). Synthesis is exact per bubble (its own
pitch and damping, no binning): a compiled (numba) loop adds each bubble's ringing from its
birth sample, as a complex phasor z(n) = e^(-d n dt + i phi(n dt)) advanced by one complex
multiplication per sample (its step itself turning by the fixed angle 2 pi f0 sigma dt^2 per
sample for the rising pitch), so the cost is the samples rung, about 10 ns each: a million 1 mm
bubbles (930 samples each) take about 9 s, a million 0.22 mm ones 2 s, with no per-bubble work
in Python.

Impacts and bubbles are mixed; if the sum would exceed -1 dBFS, the whole file is scaled down to
it (no clipping, no distortion). 48 kHz stereo float32.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline.sinks.base import RunContext, Sound, StepFrame

#: Band centres, Hz (half-octave steps from 250 Hz to 12 kHz).
BAND_CENTERS = 250.0 * 2.0 ** (np.arange(12) / 2.0)
VARIANTS = 4  # noise templates per band, picked at random per impact
PEAK = 10 ** (-1 / 20)  # -1 dBFS
#: Energy (J) of a 2 mm-radius drop at 5 m/s; such an impact bursts at amplitude 0.1 x gain.
REFERENCE_ENERGY = 0.5 * (998 * 4 / 3 * np.pi * 2e-3**3) * 5.0**2

#: Air's ratio of specific heats and the pressure at the pool's surface, Pa (Minnaert).
GAMMA, ATMOSPHERE = 1.4, 101_325.0
#: van den Doel's (2005) damping d = VISCOUS / a + THERMAL a^(-3/2) (1/s, a in m), and the
#: rise of pitch sigma = RISE x d.
VISCOUS, THERMAL, RISE = 0.13, 0.0072, 0.1
#: A bubble of this radius (m) rings at amplitude 0.1 x gain; A ~ a^(3/2).
REFERENCE_BUBBLE = 2e-3
RING_DECAY = np.log(1e3)  # a bubble rings until its envelope is down 60 dB: RING_DECAY / d s
TOP = 0.95  # of Nyquist: the highest pitch rung (higher would alias)


def minnaert_frequency(radius: np.ndarray, density: float = 998.0) -> np.ndarray:
    """Hz: f0 = sqrt(3 gamma p0 / rho) / (2 pi R), R in m (a 1 mm bubble rings near 3.3 kHz)."""
    return np.sqrt(3 * GAMMA * ATMOSPHERE / density) / (2 * np.pi * np.asarray(radius, dtype=float))


def bubble_damping(radius: np.ndarray) -> np.ndarray:
    """1/s: van den Doel's d = 0.13 / a + 0.0072 a^(-3/2), a in m (358 /s for 1 mm)."""
    a = np.asarray(radius, dtype=float)
    return VISCOUS / a + THERMAL * a**-1.5


@functools.cache
def _ring_kernel():
    """The compiled loop of :func:`bubble_sound` (numba, cached on disk: compiled once per
    install, on the first sound with bubbles)."""
    import numba

    @numba.njit(
        "void(int64[:], float64[:], float64[:], float64[:], int64[:], float64[:], float64[:], float64, float64[:, :])",
        cache=True,
        nogil=True,
    )
    def ring(where, f0, d, sigma, length, left, right, dt, out):  # pragma: no cover - compiled
        samples = out.shape[0]
        for i in range(where.shape[0]):
            # z(n) = e^(-d n dt + i phi(n dt)): a rotation per sample that itself turns by a
            # fixed angle per sample (the quadratic phase of the rising pitch), exact to round-off.
            z = 1.0 + 0.0j
            w = np.exp(complex(-d[i] * dt, 2 * np.pi * f0[i] * (dt + 0.5 * sigma[i] * dt * dt)))
            c = np.exp(complex(0.0, 2 * np.pi * f0[i] * sigma[i] * dt * dt))
            start = where[i]
            for k in range(min(length[i], samples - start)):
                out[start + k, 0] += left[i] * z.imag
                out[start + k, 1] += right[i] * z.imag
                z *= w
                w *= c

    return ring


def ring_lengths(f0: np.ndarray, d: np.ndarray, sigma: np.ndarray, sample_rate: int) -> np.ndarray:
    """Samples each bubble rings: until e^(-d t) is down 60 dB, or until its pitch f0 (1 +
    sigma t) reaches 95 % of Nyquist (none if it starts there)."""
    length = np.ceil(RING_DECAY / d * sample_rate)
    top = TOP * sample_rate / 2
    with np.errstate(divide="ignore"):
        to_top = np.where(sigma > 0, np.maximum(top / f0 - 1.0, 0.0) / np.where(sigma > 0, sigma, 1.0), np.inf)
    length = np.minimum(length, np.ceil(to_top * sample_rate))
    return np.where(f0 < top, length, 0).astype(np.int64)


def bubble_template(radius: float, sample_rate: int, *, density: float = 998.0, rise: float = RISE) -> np.ndarray:
    """One bubble of ``radius`` m ringing from t = 0 at unit amplitude, in closed form:
    sin(2 pi f0 (t + sigma t^2 / 2)) e^(-d t), sigma = ``rise`` x d, over its
    :func:`ring_lengths` (what :func:`bubble_sound` adds at each birth)."""
    f0, d = minnaert_frequency(np.array([radius]), density), bubble_damping(np.array([radius]))
    t = np.arange(ring_lengths(f0, d, rise * d, sample_rate)[0]) / sample_rate
    return np.sin(2 * np.pi * f0[0] * (t + 0.5 * rise * d[0] * t * t)) * np.exp(-d[0] * t)


def bubble_sound(
    times: np.ndarray,
    radii: np.ndarray,
    pans: np.ndarray,
    *,
    samples: int,
    sample_rate: int,
    density: float = 998.0,
    gain: float = 1.0,
    rise: float = RISE,
) -> np.ndarray:
    """(samples, 2) float64 stereo, not normalised: bubbles born at ``times`` s with ``radii``
    m and ``pans`` in [0, 1] (0 left, 1 right), each ringing from its birth at its own
    Minnaert pitch (module docstring); ``rise`` is van den Doel's xi."""
    out = np.zeros((samples, 2))
    times, radii = np.asarray(times, dtype=float), np.asarray(radii, dtype=float)
    keep = (radii > 0) & np.isfinite(radii) & np.isfinite(times)
    if not keep.any() or samples == 0:
        return out
    times, radii, pans = times[keep], radii[keep], np.asarray(pans, dtype=float)[keep]
    where = np.clip(np.rint(times * sample_rate).astype(np.int64), 0, samples - 1)
    pan = np.clip(np.nan_to_num(pans, nan=0.5), 0.0, 1.0) * (np.pi / 2)
    amplitude = 0.1 * gain * (radii / REFERENCE_BUBBLE) ** 1.5
    f0, d = minnaert_frequency(radii, density), bubble_damping(radii)
    sigma = rise * d
    length = ring_lengths(f0, d, sigma, sample_rate)
    order = np.argsort(where, kind="stable")  # in time order: each bubble's samples are near the last's
    left, right = amplitude * np.cos(pan), amplitude * np.sin(pan)
    _ring_kernel()(
        where[order],
        f0[order],
        d[order],
        sigma[order],
        length[order],
        left[order],
        right[order],
        1.0 / sample_rate,
        out,
    )
    return out


def butterworth_band(low: float, high: float, sample_rate: float) -> np.ndarray:
    """(2, 6) second-order sections [b0, b1, b2, 1, a1, a2] of the digital band-pass of
    ``low``..``high`` Hz (0 < low < high < Nyquist) made from a second-order Butterworth
    prototype: the fourth-order filter ``scipy.signal.butter(2, [low, high], "bandpass",
    output="sos")`` makes (whose sections may pair the same poles and zeros the other way).

    The prototype's poles -exp(+-i pi / 4) move to the band by s -> (s^2 + w0^2) / (B s)
    (w0^2 = w_low w_high, B = w_high - w_low, at the edges pre-warped for the bilinear
    transform z = (4 + s) / (4 - s) at a normalised rate of 2): four poles, two zeros at
    s = 0 (z = 1) and two at infinity (z = -1), gain B^2 prod(4 - 0) / prod(4 - p). The
    sections pair the zeros at -1 with one pole pair and those at 1 with the other."""
    warped = 4.0 * np.tan(np.pi * np.array([low, high]) / sample_rate)
    centre2, width = warped[0] * warped[1], warped[1] - warped[0]
    prototype = -np.exp(1j * np.pi * np.array([-1.0, 1.0]) / 4.0) * (width / 2.0)
    root = np.sqrt(prototype**2 - centre2)
    analogue = np.concatenate([prototype + root, prototype - root])
    poles = (4.0 + analogue) / (4.0 - analogue)
    gain = float(np.real(width**2 * 16.0 / np.prod(4.0 - analogue)))
    upper = poles[np.imag(poles) > 0]  # one of each conjugate pair, by the pair's angle
    upper = upper[np.argsort(np.angle(upper))[::-1]]
    a = [[1.0, -2.0 * p.real, abs(p) ** 2] for p in upper]
    return np.array([[gain, 2.0 * gain, gain, *a[0]], [1.0, -2.0, 1.0, *a[1]]])


def filter_sections(sections: np.ndarray, signal: np.ndarray) -> np.ndarray:
    """Each row of ``signal`` (R, L) through its own cascade of second-order ``sections``
    (R, K, 6), along the samples, in direct form II transposed. All rows are filtered at
    once: the loop runs over the K L section-samples, not over the rows."""
    out = np.array(signal, dtype=float)
    for k in range(sections.shape[1]):
        b0, b1, b2, _, a1, a2 = sections[:, k].T
        first = np.zeros(len(out))
        second = np.zeros(len(out))
        for n in range(out.shape[1]):
            x = out[:, n]
            y = b0 * x + first
            first = b1 * x - a1 * y + second
            second = b2 * x - a2 * y
            out[:, n] = y
    return out


def band_centers(sample_rate: int) -> np.ndarray:
    """The :data:`BAND_CENTERS` whose half-octave band starts below 95 % of Nyquist (all
    twelve from 20 kHz on; an 8 kHz sound has the lowest nine)."""
    return BAND_CENTERS[band_edges(BAND_CENTERS, sample_rate)[0] < TOP * sample_rate / 2]


def band_edges(centers: np.ndarray, sample_rate: int) -> tuple[np.ndarray, np.ndarray]:
    """Hz: the low and high edges of the half-octave bands around ``centers``, the high ones
    at most 95 % of Nyquist."""
    return centers / 2**0.25, np.minimum(centers * 2**0.25, TOP * sample_rate / 2)


def burst_templates(sample_rate: int, duration: float, *, rng: np.random.Generator) -> np.ndarray:
    """(bands, VARIANTS, L) unit-peak noise bursts of the :func:`band_centers`: band-passed
    noise, 1 ms attack, decay."""
    length = max(8, round(duration * sample_rate))
    t = np.arange(length) / sample_rate
    attack = np.minimum(1.0, t / 0.001)
    envelope = attack * np.exp(-t / (duration / 4.0))
    centers = band_centers(sample_rate)
    sections = np.stack([butterworth_band(*edges, sample_rate) for edges in zip(*band_edges(centers, sample_rate))])
    noise = rng.standard_normal((len(centers) * VARIANTS, length))  # band by band, variant by variant
    burst = filter_sections(np.repeat(sections, VARIANTS, axis=0), noise) * envelope
    burst /= np.maximum(np.abs(burst).max(axis=1), 1e-12)[:, None]
    return burst.reshape(len(centers), VARIANTS, length)


#: Samples of the impulse trains convolved at once (overlap-add): transforms that stay in cache.
BLOCK = 1 << 16


def add_bursts(out: np.ndarray, where: np.ndarray, template: np.ndarray, gains: np.ndarray, templates) -> None:
    """Adds to ``out`` (S, 2) the bursts ``templates[template[k]]`` ((T, L) templates) starting
    at samples ``where[k]``, scaled by ``gains[k]`` (K, 2) per channel: FFT convolution of each
    template's impulse train, overlap-added over blocks of :data:`BLOCK` samples. Convolution
    is linear, so each block and channel is one inverse transform of the sum, over the
    templates used there, of the train's spectrum times the template's."""
    from scipy import fft

    samples, length = len(out), templates.shape[-1]
    size = fft.next_fast_len(BLOCK + length - 1, real=True)
    spectra = fft.rfft(templates, size, axis=-1)
    order = np.argsort(where, kind="stable")
    where, template, gains = where[order], template[order], gains[order]
    for start in range(0, samples, BLOCK):
        first, last = np.searchsorted(where, [start, start + BLOCK])
        if first == last:
            continue
        spectrum = np.zeros((2, size // 2 + 1), dtype=complex)
        at, used = where[first:last] - start, template[first:last]
        for t in np.unique(used):
            chosen = used == t
            for channel in range(2):
                train = np.bincount(at[chosen], weights=gains[first:last][chosen, channel], minlength=BLOCK)
                spectrum[channel] += fft.rfft(train, size) * spectra[t]
        end = min(start + BLOCK + length - 1, samples)
        out[start:end] += fft.irfft(spectrum, size, axis=1)[:, : end - start].T


def synthesize(
    times: np.ndarray,
    energies: np.ndarray,
    radii: np.ndarray,
    pans: np.ndarray,
    *,
    duration: float,
    sample_rate: int,
    burst_duration: float,
    loudness_exponent: float,
    gain: float,
    rng: np.random.Generator,
    bubbles: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    density: float = 998.0,
) -> np.ndarray:
    """(round(duration * sample_rate), 2) float32 stereo of impacts at ``times`` s with
    ``energies`` J, drop ``radii`` m and ``pans`` in [0, 1] (0 left, 1 right), mixed with the
    ``bubbles`` (birth times s, radii m, pans) ringing in water of ``density`` kg/m^3."""
    samples = round(duration * sample_rate)
    out = np.zeros((samples, 2))
    templates = burst_templates(sample_rate, burst_duration, rng=rng)
    if bubbles is not None and len(bubbles[0]) and samples:
        out += bubble_sound(*bubbles, samples=samples, sample_rate=sample_rate, density=density, gain=gain)
    if len(times) and samples:
        where = np.clip(np.rint(times * sample_rate).astype(np.int64), 0, samples - 1)
        amplitude = 0.1 * gain * (energies / REFERENCE_ENERGY) ** loudness_exponent
        pitch = minnaert_frequency(radii, density)
        band = np.abs(np.log(pitch)[:, None] - np.log(band_centers(sample_rate))[None, :]).argmin(axis=1)
        variant = rng.integers(0, VARIANTS, len(times))
        pan = np.clip(pans, 0.0, 1.0) * (np.pi / 2)
        gains = np.stack([np.cos(pan), np.sin(pan)], axis=1) * amplitude[:, None]
        add_bursts(out, where, band * VARIANTS + variant, gains, templates.reshape(-1, templates.shape[-1]))
    peak = np.abs(out).max(initial=0.0)
    if peak > PEAK:
        out *= PEAK / peak
    return out.astype(np.float32)


class AudioSink:
    """``impacts.wav``; the finished sound is also kept as ``sound`` once the sink has closed,
    for the runner to hand to the sinks that embed it."""

    name = "audio"
    draws = False
    file_name = "impacts.wav"

    def open(self, context: RunContext) -> None:
        self.context = context
        self.sound: Sound | None = None
        self.stream = context.partial_file(self.file_name)
        low, high = context.model.bounds_min[0], context.model.bounds_max[0]
        self.x_range = (low, high) if np.isfinite(low) and np.isfinite(high) else (-5.0, 5.0)
        #: The pools' solid indices: entering a pool sounds as its bubbles, not as a burst.
        self.pools = np.array([basin.solid for basin in context.model.solids.pools], dtype=np.int64)
        self.parts: list[np.ndarray] = []
        self.bubble_parts: list[np.ndarray] = []
        self.simulated = 0.0

    def _pan(self, x: np.ndarray) -> np.ndarray:
        low, high = self.x_range
        return (x - low) / (high - low)

    def write(self, frame: StepFrame) -> None:
        self.simulated = frame.time
        impacts = frame.events.impacts
        if len(impacts):
            hits = ~np.isin(impacts.solid, self.pools) if len(self.pools) else slice(None)
            self.parts.append(
                np.stack(
                    [
                        impacts.time[hits],
                        0.5 * impacts.mass[hits] * impacts.speed[hits] ** 2,
                        impacts.radius[hits],
                        self._pan(impacts.position[hits, 0]),
                    ],
                    axis=1,
                )
            )
        bubbles = frame.events.bubbles
        if len(bubbles):
            self.bubble_parts.append(
                np.stack([bubbles.time, bubbles.radius, self._pan(bubbles.position[:, 0])], axis=1)
            )

    def close(self, status: str) -> None:
        with self.stream:  # the file this sink made at open: closed however the sound turns out
            sound = self._finish(status)
            sound.write_wav(self.stream.fileno())
        self.sound = sound

    def _finish(self, status: str) -> Sound:
        """The run's sound: the impacts and bubbles so far, over the whole run if it completed."""
        spec = self.context.run.audio
        impacts = np.concatenate(self.parts) if self.parts else np.zeros((0, 4))
        bubbles = np.concatenate(self.bubble_parts) if self.bubble_parts else np.zeros((0, 3))
        audio = synthesize(
            impacts[:, 0],
            impacts[:, 1],
            impacts[:, 2],
            impacts[:, 3],
            duration=self.context.duration if status == "completed" else self.simulated,
            sample_rate=spec.sample_rate,
            burst_duration=spec.burst_duration,
            loudness_exponent=spec.loudness_exponent,
            gain=spec.gain,
            rng=np.random.default_rng(np.random.SeedSequence([self.context.seed, 0xA0D10])),
            bubbles=(bubbles[:, 0], bubbles[:, 1], bubbles[:, 2]),
            density=self.context.model.physics.water_density,
        )
        return Sound(audio, spec.sample_rate)
