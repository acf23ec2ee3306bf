"""The one bounded text reader (lsw.io.text_file) and the three readers built on it: config YAML,
a ScanNet++ index, g2o pose graphs — same size check, same one-line errors naming the file."""
from __future__ import annotations

import re

import pytest

from lsw.config_support import MAX_YAML_BYTES, read_yaml_file
from lsw.io.datasets.scannetpp import _MAX_JSON_BYTES, _load_json
from lsw.io.text_file import read_text_file
from lsw.slam.pgo.g2o import read_g2o


def test_reads_text_with_universal_newlines(tmp_path):
    p = tmp_path / "a.txt"
    p.write_bytes(b"one\r\ntwo\rthree\n")
    assert read_text_file(p, 100, "a test file") == "one\ntwo\nthree\n"


def test_errors_name_the_file(tmp_path):
    p = tmp_path / "a.txt"
    with pytest.raises(FileNotFoundError, match=f"{p}: no such file"):
        read_text_file(p, 10, "a test file")
    p.write_bytes(b"x" * 11)
    with pytest.raises(ValueError, match=rf"{p}: 11 bytes is too large for a test file \(limit 10\)"):
        read_text_file(p, 10, "a test file")
    p.write_bytes(b"ab\xffcd")
    with pytest.raises(ValueError, match=rf"{p}: not UTF-8 text \(byte 2\)"):
        read_text_file(p, 10, "a test file")
    assert read_text_file(p, 10, "a test file", encoding="ascii", errors="replace") == "ab\ufffdcd"
    p.write_bytes(b"a\x00b")
    assert read_text_file(p, 10, "a test file") == "a\x00b"
    with pytest.raises(ValueError, match=rf"{p}: not a text file \(NUL byte\)"):
        read_text_file(p, 10, "a test file", reject_nul=True)


@pytest.mark.parametrize("reader, limit, what", [
    (read_yaml_file, MAX_YAML_BYTES, "a YAML config"),
    (_load_json, _MAX_JSON_BYTES, "a ScanNet++ index"),
    (lambda p: read_g2o(p, max_bytes=1000), 1000, "a g2o pose graph (max_bytes)"),
])
def test_readers_refuse_oversized_files_before_reading(tmp_path, reader, limit, what):
    p = tmp_path / "big"
    with open(p, "wb") as fh:      # sparse: the size is declared without writing the bytes
        fh.truncate(limit + 1)
    with pytest.raises(ValueError, match=re.escape(f"{p}: {limit + 1} bytes is too large for {what} (limit {limit})")):
        reader(p)
