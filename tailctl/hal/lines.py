"""GPIO lines for the AD7606's CONVST, BUSY and RESET: a spare expander pin, gpiod, or none."""

from __future__ import annotations

from typing import Any, Protocol

from tailctl.config import LineConfig
from tailctl.hal.bus import HardwareError
from tailctl.hal.pcf8575 import PCF8575


class Line(Protocol):
    def set(self, high: bool) -> None: ...

    def get(self) -> bool: ...

    def close(self) -> None: ...


class NoLine:
    """An unconnected line: conversions are clocked from outside, BUSY is never seen."""

    def set(self, high: bool) -> None:
        pass

    def get(self) -> bool:
        return False

    def close(self) -> None:
        pass


class ExpanderPinLine:
    """A spare PCF8575 pin; it shares the expander's shadow register with the valves."""

    def __init__(self, expander: PCF8575, pin: int, active_low: bool = False) -> None:
        self.expander = expander
        self.mask = 1 << pin
        self.active_low = active_low

    def set(self, high: bool) -> None:
        level = high != self.active_low
        self.expander.set_pins(self.mask, self.mask if level else 0)

    def get(self) -> bool:
        return bool(self.expander.read_pins() & self.mask) != self.active_low

    def close(self) -> None:
        pass


class GpiodLine:
    """A line of the Linux GPIO character device (libgpiod ≥ 2 Python bindings, extra `gpiod`)."""

    def __init__(self, cfg: LineConfig, output: bool) -> None:
        try:
            import gpiod
            from gpiod.line import Direction, Value
        except ImportError as exc:
            raise HardwareError(
                f"GPIO line {cfg.chip}:{cfg.line} needs the gpiod package "
                "(pip install 'tailctl[gpiod]')"
            ) from exc
        self._value = Value
        settings = gpiod.LineSettings(
            direction=Direction.OUTPUT if output else Direction.INPUT, active_low=cfg.active_low
        )
        try:
            self._request: Any = gpiod.request_lines(
                cfg.chip, consumer="tailctl", config={cfg.line: settings}
            )
        except OSError as exc:
            raise HardwareError(f"cannot request GPIO {cfg.chip}:{cfg.line}: {exc}") from exc
        self._offset = cfg.line

    def set(self, high: bool) -> None:
        self._request.set_value(self._offset, self._value.ACTIVE if high else self._value.INACTIVE)

    def get(self) -> bool:
        return bool(self._request.get_value(self._offset) == self._value.ACTIVE)

    def close(self) -> None:
        self._request.release()
