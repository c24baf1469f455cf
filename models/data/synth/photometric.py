"""Camera photometry of one drive: exposure over time, white balance, vignetting, sensor noise.

Seeded by ``photo_seed`` alone, so the same world and route can be re-driven with a different
exposure and noise (a revisit under other conditions). Per frame:

    raw = radiance * white_balance * vignette * gain[frame]
    DN  = 255 * raw ** (1 / gamma) + noise,  noise ~ N(0, read^2 + shot * DN)

``gain`` is a smooth random log-gain (the scene getting brighter and darker) plus occasional
steps that decay over ~1.5 s, like auto-exposure catching up after a change. The gain series is
drawn frame by frame from one stream, so frame i's gain does not depend on the sequence length;
each frame's noise comes from its own stream (photo_seed, frame), so any worker can render any
frame and get the same image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from models.errors import ShapeError

Array = np.ndarray


@dataclass(frozen=True)
class PhotometricModel:
    """Per-sequence photometric variation; ``apply`` turns a render's radiance into an 8-bit image."""

    seed: int
    gains: Array  # (N,) exposure gain per frame
    white_balance: Array  # (3,) RGB gains, mean 1
    vignette_strength: float  # relative fall-off at the image corners
    gamma: float
    read_noise_dn: float
    shot_noise_dn: float  # variance per DN of signal
    _vignette: dict[tuple[int, int], Array] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def for_sequence(cls, photo_seed: int, frames: int) -> PhotometricModel:
        """The photometry of a ``frames``-long drive seeded by ``photo_seed``."""
        rng = np.random.default_rng(np.random.SeedSequence([int(photo_seed), 101]))
        wb = np.exp(rng.normal(0.0, 0.04, 3))
        wb /= wb.mean()
        strength = float(rng.uniform(0.15, 0.4))
        gamma = float(rng.uniform(0.92, 1.08))
        read = float(rng.uniform(0.8, 2.0))
        shot = float(rng.uniform(0.02, 0.08))
        base = float(rng.normal(0.0, 0.12))
        # smooth drift: a slowly varying AR(1) in log gain, smoothed once more so that it has no kinks
        a = np.exp(-1.0 / 60.0)
        drift = np.empty(frames)
        x = y = 0.0
        steps = np.zeros(frames)
        step, decay = 0.0, np.exp(-1.0 / 15.0)
        for i in range(frames):
            x = a * x + np.sqrt(1 - a * a) * 0.12 * rng.standard_normal()
            y = 0.8 * y + 0.2 * x
            drift[i] = y
            if rng.random() < 1.0 / 250.0:  # a sudden change of scene brightness, then AE adapts
                step += rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.35)
            steps[i] = step
            step *= decay
        return cls(
            seed=int(photo_seed),
            gains=np.exp(base + drift + steps),
            white_balance=wb,
            vignette_strength=strength,
            gamma=gamma,
            read_noise_dn=read,
            shot_noise_dn=shot,
        )

    def vignette(self, height: int, width: int) -> Array:
        """(H, W) float32 relative illumination, 1 at the centre (a cos^4-like radial fall-off)."""
        key = (height, width)
        if key not in self._vignette:
            y, x = np.mgrid[0:height, 0:width].astype(np.float32)
            r2 = ((x - (width - 1) / 2) / (width / 2)) ** 2 + ((y - (height - 1) / 2) / (width / 2)) ** 2
            corner = (height / width) ** 2 + 1.0
            self._vignette[key] = (1.0 - self.vignette_strength * (r2 / corner) ** 1.5).astype(np.float32)
        return self._vignette[key]

    def apply(self, radiance: Array, frame: int) -> Array:
        """(H, W, 3) float radiance in [0, ~1] -> (H, W, 3) uint8 for frame index ``frame``."""
        if radiance.ndim != 3 or radiance.shape[2] != 3:
            raise ShapeError(f"apply: expected radiance (H, W, 3), got {radiance.shape}")
        if not 0 <= frame < len(self.gains):
            raise ShapeError(f"apply: frame {frame} outside this sequence's {len(self.gains)} frames")
        H, W = radiance.shape[:2]
        gain = (self.white_balance * self.gains[frame]).astype(np.float32)
        raw = radiance * self.vignette(H, W)[..., None] * gain
        np.clip(raw, 0.0, 1.0, out=raw)
        dn = 255.0 * raw ** np.float32(1.0 / self.gamma)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 202, int(frame)]))
        sigma = np.sqrt(self.read_noise_dn**2 + self.shot_noise_dn * dn)
        dn += sigma * rng.standard_normal(dn.shape, dtype=np.float32)
        np.maximum(dn, 0.0, out=dn)  # convertScaleAbs would fold negative noise up
        return cv2.convertScaleAbs(dn)
