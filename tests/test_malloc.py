"""tune_malloc raises glibc's thresholds where there is a glibc with mallopt, does nothing with
NSR_MALLOC_TUNING=off, and never raises where there is no glibc (or one without mallopt)."""

from __future__ import annotations

import ctypes

import pytest

from certifier.run.backends import tune_malloc


def _has_glibc_mallopt() -> bool:
    try:
        return hasattr(ctypes.CDLL("libc.so.6"), "mallopt")
    except OSError:
        return False


@pytest.mark.skipif(not _has_glibc_mallopt(), reason="no glibc with mallopt here")
def test_glibc_thresholds_are_raised(monkeypatch):
    monkeypatch.delenv("NSR_MALLOC_TUNING", raising=False)
    assert tune_malloc() is True
    monkeypatch.setenv("NSR_MALLOC_TUNING", "off")
    assert tune_malloc() is False


@pytest.mark.parametrize("libc", ["missing", "no mallopt"])
def test_without_glibc_it_does_nothing(monkeypatch, libc):
    monkeypatch.delenv("NSR_MALLOC_TUNING", raising=False)

    def fake(name):
        if libc == "missing":
            raise OSError(f"{name}: cannot open shared object file")
        return object()  # a library without mallopt: AttributeError on use

    monkeypatch.setattr(ctypes, "CDLL", fake)
    assert tune_malloc() is False
