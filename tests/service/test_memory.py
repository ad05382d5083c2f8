"""service.memory.HeapTrimmer: RSS checked at most once per period, malloc_trim only when RSS grew past the slack,
off at 0, wired into settings and the CLI."""

from __future__ import annotations

import platform

import pytest

from service.cli import build_parser
from service.memory import HeapTrimmer
from service.settings import StartupError, load_worker_settings

MIB = 1024 * 1024


class FakeRss:
    def __init__(self, mib: float) -> None:
        self.mib = mib

    def __call__(self) -> int:
        return int(self.mib * MIB)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_checks_once_per_period_and_trims_only_when_rss_grew():
    rss = FakeRss(700)
    trimmer = HeapTrimmer(5.0, slack_bytes=16 * MIB, rss=rss)
    assert trimmer.available
    start = trimmer._last
    assert not trimmer.maybe_trim(start + 1.0) and trimmer.checks == 0  # within the period: no check
    assert not trimmer.maybe_trim(start + 5.0)  # first check: the reference level
    assert trimmer.reference_bytes == 700 * MIB and trimmer.checks == 1
    rss.mib = 715  # within the slack: steady state, no trim
    assert not trimmer.maybe_trim(start + 10.0)
    rss.mib = 760  # stepped up: trim
    assert trimmer.maybe_trim(start + 15.0) and trimmer.trims == 1
    assert not trimmer.maybe_trim(start + 17.0)  # period
    rss.mib = 705  # back at the working level after the trim
    assert not trimmer.maybe_trim(start + 20.0)
    assert trimmer.reference_bytes == 700 * MIB and trimmer.trims == 1


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")
def test_a_level_that_survives_a_trim_becomes_the_reference():
    rss = FakeRss(700)
    trimmer = HeapTrimmer(1.0, slack_bytes=16 * MIB, rss=rss)
    start = trimmer._last
    assert not trimmer.maybe_trim(start + 1.0)
    rss.mib = 900  # larger batches: live memory grew
    assert trimmer.maybe_trim(start + 2.0)
    assert not trimmer.maybe_trim(start + 3.0)  # still high after the trim: the new working level
    assert trimmer.reference_bytes == 900 * MIB
    assert not trimmer.maybe_trim(start + 4.0) and trimmer.trims == 1  # no trim on every period


def test_real_rss_is_read():
    from service.memory import rss_bytes

    assert rss_bytes() > 10 * MIB  # this Python process with pytest loaded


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
