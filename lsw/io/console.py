"""Console output a person reads at a glance: progress bars and log lines that never cut each other.

* :func:`progress` — a progress display on stderr. On a terminal a tqdm bar; anywhere else (a file, a
  pipe, CI, a test capturing the output) no carriage returns at all: one plain line at the start, then at
  most one every ``PLAIN_EVERY_S`` seconds, and one at the end. Nothing with ``--quiet``.
* :class:`ConsoleHandler` — the ``lsw`` command's logging handler: every record is one whole line written
  through the bars' own writer (``tqdm.write``: the bars are cleared, the line written, the bars redrawn),
  so a log line never lands inside a bar line.
* :class:`LiveLine` — one status line rewritten in place on a terminal (``lsw batch``'s summary), each
  new text on a line of its own elsewhere; log lines are written above it the same way.
* :func:`set_verbosity` — ``QUIET`` (warnings and errors only, no progress), ``NORMAL``, ``VERBOSE`` (debug
  lines with the logger's name): the CLI's ``--quiet`` / ``--verbose``.

Library code (``lsw.slam``, ``lsw.eval``) asks for a display with ``progress(...)`` and logs with
``logging``; only the CLI installs the handler, so a program using lsw as a library keeps its own logging.
"""
from __future__ import annotations

import logging
import sys
import threading
import time

QUIET, NORMAL, VERBOSE = -1, 0, 1
PLAIN_EVERY_S = 10.0          # a plain (non-terminal) progress line at most this often

_STATE = {"verbosity": NORMAL}
_LOCK = threading.RLock()
_OPEN: list = []              # the Progress displays shown now


def set_verbosity(level: int) -> None:
    _STATE["verbosity"] = int(level)


def verbosity() -> int:
    return _STATE["verbosity"]


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _fmt_rate(n: float, seconds: float, unit: str) -> str:
    if seconds <= 0:
        return f"? {unit}/s"
    rate = n / seconds
    return f"{rate:.2f} {unit}/s" if rate >= 1 else f"{1 / rate:.2f} s/{unit}"


class Progress:
    """One progress display (see the module doc): ``update(n, postfix)``, ``set_postfix(dict)``,
    ``close()``; also a context manager. ``enabled=False`` (or ``--quiet``) shows nothing."""

    def __init__(self, total=None, desc: str = "", unit: str = "it", initial: int = 0, enabled: bool = True,
                 stream=None, leave: bool = True):
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled and verbosity() > QUIET
        self.postfix: dict = {}
        self._bar = None
        self._t0 = self._last = time.monotonic()
        self._start = initial
        if not self.enabled:
            return
        with _LOCK:
            if _is_terminal(self.stream):
                from tqdm import tqdm
                self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=self.stream,
                                 dynamic_ncols=True, leave=leave)
            else:
                self._line()
            _OPEN.append(self)

    def _line(self) -> None:
        elapsed = time.monotonic() - self._t0
        count = f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"
        pct = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        extra = "".join(f", {k}={v}" for k, v in self.postfix.items())
        rate = f", {_fmt_rate(self.n - self._start, elapsed, self.unit)}" if self.n > self._start else ""
        self.stream.write(f"{self.desc}: {count} {self.unit}s{pct}, {elapsed:.0f} s{rate}{extra}\n")
        self.stream.flush()
        self._last = time.monotonic()

    def set_postfix(self, postfix: dict) -> None:
        self.postfix = {k: v for k, v in postfix.items()}
        if self._bar is not None:
            self._bar.set_postfix(self.postfix, refresh=False)

    def update(self, n: int = 1, postfix: dict | None = None) -> None:
        if postfix is not None:
            self.set_postfix(postfix)
        self.n += n
        if not self.enabled:
            return
        with _LOCK:
            if self._bar is not None:
                self._bar.update(n)
            elif time.monotonic() - self._last >= PLAIN_EVERY_S:
                self._line()

    def close(self) -> None:
        if not self.enabled:
            return
        with _LOCK:
            if self in _OPEN:
                _OPEN.remove(self)
                if self._bar is not None:
                    self._bar.close()
                else:
                    self._line()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def progress(total=None, desc: str = "", unit: str = "it", initial: int = 0, enabled: bool = True,
             leave: bool = True) -> Progress:
    """A :class:`Progress` display on stderr (see the module doc)."""
    return Progress(total, desc, unit, initial, enabled, leave=leave)


class LiveLine:
    """A status line on ``stream`` (stderr): on a terminal rewritten in place (``show(text)``), with
    :func:`write_line` lines printed above it; elsewhere a changed text is a new line. ``show(text,
    final=True)`` ends the line (it stays, the next one starts below). Nothing with ``--quiet`` unless
    ``final``."""

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = _is_terminal(self.stream)
        self.text = ""
        self._last_plain = None
        with _LOCK:
            _OPEN.append(self)

    def show(self, text: str, final: bool = False) -> None:
        with _LOCK:
            self.text = "" if final else text
            if verbosity() <= QUIET and not final:
                return
            if self.tty:
                self.stream.write("\r\033[K" + text + ("\n" if final else ""))
            elif final or text != self._last_plain:
                self.stream.write(text + "\n")
            self._last_plain = text
            self.stream.flush()

    def _clear(self) -> None:
        if self.tty and self.text:
            self.stream.write("\r\033[K")

    def _redraw(self) -> None:
        if self.tty and self.text and verbosity() > QUIET:
            self.stream.write(self.text)
            self.stream.flush()

    def close(self) -> None:
        with _LOCK:
            if self in _OPEN:
                _OPEN.remove(self)
            if self.tty and self.text:
                self.stream.write("\n")
                self.text = ""


def write_line(text: str, stream=None) -> None:
    """Write one whole line to ``stream`` (stderr) without cutting a progress bar or live line shown there."""
    stream = stream if stream is not None else sys.stderr
    with _LOCK:
        lives = [x for x in _OPEN if isinstance(x, LiveLine) and x.stream is stream]
        for live in lives:
            live._clear()
        if any(getattr(p, "_bar", None) is not None for p in _OPEN):
            from tqdm import tqdm
            tqdm.write(text, file=stream)
        else:
            stream.write(text + "\n")
            stream.flush()
        for live in lives:
            live._redraw()


class ConsoleHandler(logging.Handler):
    """A logging handler writing each record as whole lines through :func:`write_line`. The stream is
    looked up at each record (``sys.stderr`` unless given), so a redirected stderr is honoured."""

    def __init__(self, stream=None):
        super().__init__()
        self._stream = stream

    def emit(self, record: logging.LogRecord) -> None:
        try:
            write_line(self.format(record), self._stream if self._stream is not None else sys.stderr)
        except Exception:   # logging must never stop a run
            self.handleError(record)


class _Formatter(logging.Formatter):
    """``message`` for INFO, ``WARNING: message`` above it; verbose: ``LEVEL logger: message``."""

    def format(self, record: logging.LogRecord) -> str:
        if verbosity() >= VERBOSE:
            self._style._fmt = "%(levelname)s %(name)s: %(message)s"
        elif record.levelno > logging.INFO:
            self._style._fmt = "%(levelname)s: %(message)s"
        else:
            self._style._fmt = "%(message)s"
        return super().format(record)


def setup_logging(level: int) -> ConsoleHandler:
    """Install the console handler on the root logger for a command at verbosity ``level``: lsw's own
    INFO lines at NORMAL (other libraries' from WARNING), everything from DEBUG at VERBOSE, warnings and
    errors only at QUIET; Python warnings go through it too. Replaces an earlier ConsoleHandler."""
    set_verbosity(level)
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, ConsoleHandler):
            root.removeHandler(h)
    handler = ConsoleHandler()
    handler.setFormatter(_Formatter())
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if level >= VERBOSE else logging.WARNING)
    logging.getLogger("lsw").setLevel(logging.DEBUG if level >= VERBOSE else
                                      logging.INFO if level == NORMAL else logging.WARNING)
    logging.captureWarnings(True)
    return handler
