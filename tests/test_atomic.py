"""p2data.atomic: an output is whole or absent, flushed to disk unless P2DATA_FSYNC=0 (the
test suite's setting: tests/conftest.py)."""

from __future__ import annotations

import os

import pytest

from p2data import atomic
from p2data.errors import InputError


def _write(tmp_path, monkeypatch) -> tuple[list[int], object]:
    calls: list[int] = []
    real = os.fsync
    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    out = tmp_path / "sub" / "out.json"
    with atomic.atomic_path(out) as tmp:
        tmp.write_text("whole")
    return calls, out


def test_by_default_a_commit_flushes_the_file_and_its_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("P2DATA_FSYNC", raising=False)
    calls, out = _write(tmp_path, monkeypatch)
    assert len(calls) == 2 and out.read_text() == "whole"
    assert list(out.parent.iterdir()) == [out]  # no temporary file left


def test_p2data_fsync_0_skips_the_flushes_not_the_rename(tmp_path, monkeypatch):
    monkeypatch.setenv("P2DATA_FSYNC", "0")
    calls, out = _write(tmp_path, monkeypatch)
    assert calls == [] and out.read_text() == "whole"
    assert list(out.parent.iterdir()) == [out]


def test_another_value_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("P2DATA_FSYNC", "no")
    with pytest.raises(InputError, match="P2DATA_FSYNC='no': must be one of 1, 0"):
        _write(tmp_path, monkeypatch)
    assert not (tmp_path / "sub" / "out.json").exists()
