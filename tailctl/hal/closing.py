"""`with` support for anything whose `close()` shuts the valves and releases buses."""

from __future__ import annotations

from types import TracebackType
from typing import Self


class Closing:
    """Closes on every way out of a ``with`` block, exceptions and Ctrl-C included."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
