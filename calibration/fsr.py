"""FSR taxel check: rest level and noise per channel, response to known loads, bad taxels.

Rest: fingertips free. Loads: a known weight resting on one fingertip pad at a time, which
presses that finger's four regions. Each channel's response (counts above rest) over the
load gives a gain in counts per newton; the check flags channels that are dead (no
response, or stuck), saturated (at full scale), noisy, preloaded at rest, or far from the
other channels' gain. It is a health check and a rest baseline, not a force calibration:
the weight's share on each region depends on how it sits.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uvta.drivers.fsr_codec import ADC_MAX
from uvta.hand import FINGERS

REGIONS = ("distal-radial", "distal-ulnar", "proximal-radial", "proximal-ulnar")
CHANNEL_NAMES = tuple(f"{f}/{r}" for f in FINGERS for r in REGIONS)
GRAVITY = 9.81


@dataclass(frozen=True)
class FsrCheckConfig:
    """Thresholds (ADC counts unless noted)."""

    adc_max: int = ADC_MAX
    saturation_margin: int = 10  # within this of full scale: saturated
    max_rest_level: int = 1000  # above: preloaded (glove too tight, sensor bent)
    max_rest_noise: float = 15.0  # rest standard deviation above: noisy
    min_response: float = 50.0  # loaded minus rest below: dead
    gain_factor: float = 4.0  # gain beyond median * or / this: outlier


@dataclass
class LoadStep:
    """Counts recorded with a known load on one finger's pad."""

    name: str
    finger: int  # 0 thumb ... 4 little
    load_n: float
    counts: np.ndarray  # (n, 20)


@dataclass
class FsrResult:
    """Per-channel rest, noise, gain and flags."""

    rest_level: np.ndarray  # (20,) median counts at rest
    rest_noise: np.ndarray  # (20,) std at rest
    gain: np.ndarray  # (20,) counts per newton (NaN when not loaded)
    flags: dict[str, list[str]] = field(default_factory=dict)  # channel name -> problems
    loads: list[dict[str, Any]] = field(default_factory=list)

    @property
    def bad_channels(self) -> list[str]:
        """Names of the channels with a dead or saturated flag."""
        return [c for c, f in self.flags.items() if any(x in ("dead", "saturated") for x in f)]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready section of the rig calibration."""
        return {
            "channels": list(CHANNEL_NAMES),
            "rest_level": [float(x) for x in self.rest_level],
            "rest_noise": [round(float(x), 3) for x in self.rest_noise],
            "gain_counts_per_newton": [
                None if np.isnan(g) else round(float(g), 2) for g in self.gain
            ],
            "flags": self.flags,
            "loads": self.loads,
        }


def check_fsr(
    rest: np.ndarray, loads: list[LoadStep], config: FsrCheckConfig | None = None
) -> FsrResult:
    """Rest baseline and taxel health from a rest recording (n, 20) and load steps."""
    cfg = config or FsrCheckConfig()
    rest = np.asarray(rest, dtype=np.float64)
    level = np.median(rest, axis=0)
    noise = rest.std(axis=0)
    gain = np.full(20, np.nan)
    loaded_level = np.full(20, np.nan)
    flags: dict[str, list[str]] = {}
    for step in loads:
        ch = np.arange(4 * step.finger, 4 * step.finger + 4)
        med = np.median(np.asarray(step.counts, float)[:, ch], axis=0)
        loaded_level[ch] = med
        gain[ch] = (med - level[ch]) / step.load_n
    full = cfg.adc_max - cfg.saturation_margin
    responding = (loaded_level - level) >= cfg.min_response
    median_gain = np.nanmedian(gain[responding]) if responding.any() else np.nan
    for c, name in enumerate(CHANNEL_NAMES):
        problems = []
        if level[c] >= full or (loaded_level[c] >= full and not responding[c]):
            problems.append("saturated")
        elif noise[c] == 0 and level[c] <= 0:
            problems.append("dead")  # stuck at zero: open circuit
        elif not np.isnan(loaded_level[c]) and not responding[c]:
            problems.append("dead")
        elif loaded_level[c] >= full:
            problems.append("saturated under load")
        if level[c] > cfg.max_rest_level and level[c] < full:
            problems.append("preloaded")
        if noise[c] > cfg.max_rest_noise:
            problems.append("noisy")
        g = gain[c]
        if (
            responding[c]
            and np.isfinite(median_gain)
            and not (median_gain / cfg.gain_factor <= g <= median_gain * cfg.gain_factor)
        ):
            problems.append("gain outlier")
        if np.isnan(loaded_level[c]):
            problems.append("not loaded")
        if problems:
            flags[name] = problems
    described = [
        {"name": s.name, "finger": FINGERS[s.finger], "load_n": s.load_n, "samples": len(s.counts)}
        for s in loads
    ]
    return FsrResult(level, noise, gain, flags, described)
