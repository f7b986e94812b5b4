"""Audio sink: ``impacts.wav``, the random noise of water striking solids (the paper's sound).

Each impact is a short burst of band-passed noise at its simulation time: the band is centred
on the Minnaert pitch of the drop (f0 = 3.29 / R Hz, R in m), the amplitude grows with the
impact energy, and the burst is panned left-right by the impact's x position in the scene.
Bursts are summed per band by FFT convolution of an impulse train with a few noise templates,
so a million impacts cost a few convolutions. If the sum would exceed -1 dBFS, the whole file
is scaled down to it (no clipping, no distortion). 48 kHz stereo float32.
"""

from __future__ import annotations

import numpy as np

from pipeline.sinks.base import RunContext, Sound, StepFrame

#: Band centres, Hz (half-octave steps from 250 Hz to 12 kHz).
BAND_CENTERS = 250.0 * 2.0 ** (np.arange(12) / 2.0)
VARIANTS = 4  # noise templates per band, picked at random per impact
PEAK = 10 ** (-1 / 20)  # -1 dBFS
#: Energy (J) of a 2 mm-radius drop at 5 m/s; such an impact bursts at amplitude 0.1 x gain.
REFERENCE_ENERGY = 0.5 * (998 * 4 / 3 * np.pi * 2e-3**3) * 5.0**2


def minnaert_frequency(radius: np.ndarray) -> np.ndarray:
    """Hz: f0 = 3.29 / R, R in m (a 1 mm bubble rings near 3.3 kHz)."""
    return 3.29 / radius


def burst_templates(sample_rate: int, duration: float, *, rng: np.random.Generator) -> np.ndarray:
    """(bands, VARIANTS, L) unit-peak noise bursts: band-passed noise, 1 ms attack, decay."""
    from scipy import signal  # half a second to import: paid when the sound is made, not at start-up

    length = max(8, round(duration * sample_rate))
    t = np.arange(length) / sample_rate
    attack = np.minimum(1.0, t / 0.001)
    envelope = attack * np.exp(-t / (duration / 4.0))
    templates = np.empty((len(BAND_CENTERS), VARIANTS, length))
    nyquist = sample_rate / 2
    for b, center in enumerate(BAND_CENTERS):
        low, high = center / 2**0.25, min(center * 2**0.25, 0.95 * nyquist)
        sos = signal.butter(2, [low, high], btype="bandpass", fs=sample_rate, output="sos")
        for v in range(VARIANTS):
            burst = signal.sosfilt(sos, rng.standard_normal(length)) * envelope
            templates[b, v] = burst / max(np.abs(burst).max(), 1e-12)
    return templates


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
) -> np.ndarray:
    """(round(duration * sample_rate), 2) float32 stereo of impacts at ``times`` s with
    ``energies`` J, drop ``radii`` m and ``pans`` in [0, 1] (0 left, 1 right)."""
    from scipy import signal

    samples = round(duration * sample_rate)
    out = np.zeros((samples, 2))
    templates = burst_templates(sample_rate, burst_duration, rng=rng)
    if len(times) == 0 or samples == 0:
        return out.astype(np.float32)
    where = np.clip(np.rint(times * sample_rate).astype(np.int64), 0, samples - 1)
    amplitude = 0.1 * gain * (energies / REFERENCE_ENERGY) ** loudness_exponent
    band = np.abs(np.log(minnaert_frequency(radii))[:, None] - np.log(BAND_CENTERS)[None, :]).argmin(axis=1)
    variant = rng.integers(0, VARIANTS, len(times))
    pan = np.clip(pans, 0.0, 1.0) * (np.pi / 2)
    gains = np.stack([np.cos(pan), np.sin(pan)], axis=1) * amplitude[:, None]
    for b in np.unique(band):
        for v in range(VARIANTS):
            chosen = (band == b) & (variant == v)
            if not chosen.any():
                continue
            for channel in range(2):
                train = np.bincount(where[chosen], weights=gains[chosen, channel], minlength=samples)
                out[:, channel] += signal.oaconvolve(train, templates[b, v])[:samples]
    peak = np.abs(out).max()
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
        self.parts: list[np.ndarray] = []
        self.simulated = 0.0

    def write(self, frame: StepFrame) -> None:
        self.simulated = frame.time
        impacts = frame.events.impacts
        if len(impacts) == 0:
            return
        low, high = self.x_range
        self.parts.append(
            np.stack(
                [
                    impacts.time,
                    0.5 * impacts.mass * impacts.speed**2,
                    impacts.radius,
                    (impacts.position[:, 0] - low) / (high - low),
                ],
                axis=1,
            )
        )

    def close(self, status: str) -> None:
        with self.stream:  # the file this sink made at open: closed however the sound turns out
            sound = self._finish(status)
            sound.write_wav(self.stream.fileno())
        self.sound = sound

    def _finish(self, status: str) -> Sound:
        """The run's sound: the impacts so far, over the whole run if it completed."""
        spec = self.context.run.audio
        impacts = np.concatenate(self.parts) if self.parts else np.zeros((0, 4))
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
        )
        return Sound(audio, spec.sample_rate)
