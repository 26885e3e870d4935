"""structlog set up so that logging never does I/O on the caller's thread.

Events are rendered where they are logged (cheap, CPU only) and put on a bounded queue; one
background thread writes them to the stream (stderr → journald under systemd). A full queue
drops the line and counts it instead of blocking: the tick thread must never wait for a
terminal or a disk. `flush()` drains the queue before the process exits.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
from typing import Any, TextIO

import structlog

QUEUE_LINES = 10_000
LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
}


class BackgroundWriter:
    """A thread that writes queued lines to ``stream``; lines beyond the queue are dropped."""

    def __init__(self, stream: TextIO, maxsize: int = QUEUE_LINES) -> None:
        self.stream = stream
        self.dropped = 0
        self._queue: queue.Queue[str | None] = queue.Queue(maxsize)
        self._thread = threading.Thread(target=self._run, name="log-writer", daemon=True)
        self._thread.start()

    @property
    def thread(self) -> threading.Thread:
        """The writing thread (the daemon schedules it beside the tick)."""
        return self._thread

    def put(self, line: str) -> None:
        try:
            self._queue.put_nowait(line)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            line = self._queue.get()
            if line is None:
                self._queue.task_done()
                return
            try:
                self.stream.write(line + "\n")
                if self._queue.empty():
                    self.stream.flush()
            except (OSError, ValueError):
                self.dropped += 1
            self._queue.task_done()

    def flush(self) -> None:
        """Wait until every queued line is written."""
        self._queue.join()

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()


class _QueueLogger:
    """The structlog logger at the end of the chain: hands the rendered line over."""

    def __init__(self, writer: BackgroundWriter) -> None:
        self._writer = writer

    def msg(self, message: str) -> None:
        self._writer.put(message)

    debug = info = warning = warn = error = critical = exception = fatal = log = msg


_writer: BackgroundWriter | None = None


def configure(level: str = "info", fmt: str = "json", stream: TextIO | None = None) -> None:
    """Route structlog through a background writer (idempotent: replaces an earlier one)."""
    global _writer
    if _writer is not None:
        _writer.flush()
        _writer.close()
    _writer = BackgroundWriter(stream or sys.stderr)
    writer = _writer
    renderer: Any = (
        structlog.processors.JSONRenderer()
        if fmt == "json"
        else structlog.dev.ConsoleRenderer(colors=False)
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level]),
        logger_factory=lambda *_: _QueueLogger(writer),
        cache_logger_on_first_use=False,
    )


def flush() -> None:
    if _writer is not None:
        _writer.flush()


def writer() -> BackgroundWriter | None:
    """The current background writer (benchmarks time its writes)."""
    return _writer


def dropped_lines() -> int:
    return 0 if _writer is None else _writer.dropped
