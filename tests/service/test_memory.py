"""service.memory.HeapTrimmer: malloc_trim at most once per period, off at 0, wired into settings and the CLI."""

from __future__ import annotations

import platform

import pytest

from service.cli import build_parser
from service.memory import HeapTrimmer
from service.settings import StartupError, load_worker_settings


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_trims_at_most_once_per_period_when_idle_and_rarely_between_batches():
    trimmer = HeapTrimmer(5.0, busy_period_s=30.0)
    assert trimmer.available
    start = trimmer._last
    assert not trimmer.maybe_trim(start + 1.0, idle=True)
    assert trimmer.maybe_trim(start + 5.0, idle=True)
    assert not trimmer.maybe_trim(start + 9.0, idle=True)
    assert trimmer.maybe_trim(start + 10.5, idle=True)
    assert trimmer.trims == 2
    # between batches (a cloud may be waiting): only once the busy period has passed
    assert not trimmer.maybe_trim(start + 20.0)
    assert not trimmer.maybe_trim(start + 40.0)
    assert trimmer.maybe_trim(start + 41.0)
    assert trimmer.trims == 3
    # a period longer than the busy one is the floor for both
    assert HeapTrimmer(60.0, busy_period_s=30.0).busy_period_s == 60.0


def test_period_zero_turns_it_off():
    trimmer = HeapTrimmer(0.0)
    assert not trimmer.available
    assert not trimmer.maybe_trim(1e9)
    assert trimmer.trims == 0


def test_setting_and_flag():
    assert load_worker_settings().heap_trim_period_s == 1.0
    args = build_parser().parse_args(["run", "--heap-trim-period-s", "0"])
    assert args.heap_trim_period_s == 0.0
    assert load_worker_settings(heap_trim_period_s=args.heap_trim_period_s).heap_trim_period_s == 0.0
    with pytest.raises(StartupError, match="heap_trim_period_s"):
        load_worker_settings(heap_trim_period_s=-1.0)
