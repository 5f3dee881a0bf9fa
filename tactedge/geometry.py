"""Sensor geometry and window specification: data, not code."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from tactedge.errors import ConfigError

__all__ = ["SensorGeometry", "WindowSpec"]


@dataclass(frozen=True)
class SensorGeometry:
    """A taxel array: ``rows × cols`` taxels sampled at ``rate_hz`` with ``adc_bits`` bits.

    The default is the TactMat skin: 4×4 taxels, 750 Hz, 8-bit values (0–255).
    """

    rows: int = 4
    cols: int = 4
    rate_hz: float = 750.0
    adc_bits: int = 8

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ConfigError(f"a skin needs at least 1×1 taxels, got {self.rows}×{self.cols}")
        if not self.rate_hz > 0:
            raise ConfigError(f"rate_hz must be positive, got {self.rate_hz}")
        if not 1 <= self.adc_bits <= 16:
            raise ConfigError(f"adc_bits must be within 1..16, got {self.adc_bits}")

    @property
    def taxels(self) -> int:
        """Number of taxels, ``rows * cols`` (the model's taxel axis, row-major)."""
        return self.rows * self.cols

    @property
    def adc_max(self) -> int:
        """The largest raw value the ADC can report (saturation level)."""
        return (1 << self.adc_bits) - 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorGeometry:
        try:
            return cls(
                rows=int(d["rows"]),
                cols=int(d["cols"]),
                rate_hz=float(d["rate_hz"]),
                adc_bits=int(d["adc_bits"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"not a sensor geometry: {d!r}") from exc


@dataclass(frozen=True)
class WindowSpec:
    """Sliding windows of ``length`` frames, a new one every ``stride`` frames."""

    length: int = 1000
    stride: int = 250

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ConfigError(f"window length must be >= 1, got {self.length}")
        if self.stride < 1:
            raise ConfigError(f"window stride must be >= 1, got {self.stride}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WindowSpec:
        try:
            return cls(length=int(d["length"]), stride=int(d["stride"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"not a window spec: {d!r}") from exc
