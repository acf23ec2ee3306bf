"""The one bounded reader of text files from strangers (config YAML, a ScanNet++ index's JSON, g2o pose
graphs): the size is checked before a byte is read, decoding problems and NUL bytes are one-line errors
naming the file, and line breaks are those of a text-mode read (``\\r\\n`` and ``\\r`` become ``\\n``)."""
from __future__ import annotations

from pathlib import Path


def checked_file_size(path: Path, limit: int, what: str) -> int:
    """Size [bytes] of the file at ``path``, checked before it is read: a one-line ValueError naming the
    file when it exceeds ``limit`` ("PATH: N bytes is too large for WHAT (limit L)")."""
    size = Path(path).stat().st_size
    if size > limit:
        raise ValueError(f"{path}: {size} bytes is too large for {what} (limit {limit})")
    return size


def read_text_file(path, limit: int, what: str, *, encoding: str = "utf-8", errors: str = "strict",
                   reject_nul: bool = False, missing: str | None = None) -> str:
    """The text of the file at ``path`` (at most ``limit`` bytes, ``what`` names the expected content in
    the size error). Errors, each one line naming the file: FileNotFoundError (``missing``, default
    "PATH: no such file"); ValueError for a file over ``limit`` (:func:`checked_file_size`), bytes that
    are not ``encoding`` ("PATH: not UTF-8 text (byte N)" with ``errors="strict"``; ``"replace"`` keeps
    going with U+FFFD) and, with ``reject_nul``, a NUL byte ("PATH: not a text file (NUL byte)")."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(missing if missing is not None else f"{path}: no such file")
    checked_file_size(path, limit, what)
    try:
        text = path.read_bytes().decode(encoding, errors)
    except UnicodeDecodeError as exc:
        label = "UTF-8" if encoding.replace("-", "").lower() == "utf8" else encoding
        raise ValueError(f"{path}: not {label} text (byte {exc.start})") from None
    if reject_nul and "\x00" in text:
        raise ValueError(f"{path}: not a text file (NUL byte)")
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text
