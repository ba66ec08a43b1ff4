"""The FP32 FMA peak arithmetic of bench/sidebyside.py and the reading of its factors from /proc/cpuinfo."""

from __future__ import annotations

import doctest
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "sidebyside.py"


@pytest.fixture(scope="module")
def sbs(script):
    return script


def _cpuinfo(vendor: str, family: int, model: int, flags: str, mhz: float, cores: list[tuple[int, int]]) -> str:
    """A /proc/cpuinfo text with one entry per logical CPU, each at (physical id, core id)."""
    return "\n".join(
        f"processor\t: {i}\nvendor_id\t: {vendor}\ncpu family\t: {family}\nmodel\t\t: {model}\n"
        f"cpu MHz\t\t: {mhz}\nphysical id\t: {p}\ncore id\t\t: {c}\nflags\t\t: {flags}\n"
        for i, (p, c) in enumerate(cores))


def test_peak_is_the_product_of_its_factors(sbs):
    assert sbs.peak_fp32_gflops(2, 2.25, 2, 8) == 2 * 2.25 * 2 * 8 * 2 == 144.0
    assert sbs.peak_fp32_gflops(1, 3.0, 2, 16) == 192.0
    assert sbs.peak_fp32_gflops(4, 1.0, 1, 4) == 32.0
    for bad in ((0, 2.0, 2, 8), (2, 0.0, 2, 8), (2, 2.0, 0, 8), (2, 2.0, 2, 0)):
        with pytest.raises(ValueError):
            sbs.peak_fp32_gflops(*bad)


def test_docstring_example(sbs):
    # bench/ is not among pytest's doctest paths, so its example is run here.
    runner = doctest.DocTestRunner()
    tests = doctest.DocTestFinder().find(sbs.peak_fp32_gflops, globs=vars(sbs))
    for t in tests:
        runner.run(t)
    assert tests and runner.tries > 0 and runner.failures == 0


def test_zen2_vm_two_cores(sbs):
    text = _cpuinfo("AuthenticAMD", 23, 49, "fpu sse sse2 fma avx avx2", 2245.782, [(0, 0), (0, 1)])
    peak = sbs.cpu_peak(text, threads=2)
    assert (peak.cores, peak.fma_units, peak.simd_lanes) == (2, 2, 8)
    assert peak.ghz == pytest.approx(2.245782)
    assert peak.gflops == pytest.approx(2 * 2.245782 * 2 * 8 * 2)
    assert "Zen 2" in peak.how["FMA units x lanes"]
    assert "cpu MHz" in peak.how["clock"]
    assert sbs.cpu_peak(text, threads=1).cores == 1


def test_smt_siblings_share_a_core(sbs):
    # 4 logical CPUs on 2 physical cores: 4 threads still have only 2 cores' FMA units.
    text = _cpuinfo("GenuineIntel", 6, 85, "fma avx avx2 avx512f", 2000.0, [(0, 0), (0, 1), (0, 0), (0, 1)])
    peak = sbs.cpu_peak(text, threads=4)
    assert (peak.cores, peak.fma_units, peak.simd_lanes) == (2, 2, 16)
    assert "ASSUMED" in peak.how["FMA units x lanes"]


def test_lscpu_max_clock_wins(sbs):
    text = _cpuinfo("AuthenticAMD", 25, 33, "fma avx avx2", 1800.0, [(0, 0)])
    peak = sbs.cpu_peak(text, threads=2, lscpu="Model name: x\nCPU max MHz:  4500.0000\nCPU min MHz: 550\n")
    assert peak.ghz == pytest.approx(4.5) and peak.cores == 1 and peak.fma_units == 2
    assert "Zen 3" in peak.how["FMA units x lanes"]


def test_older_and_narrower_units(sbs):
    zen1 = sbs.cpu_peak(_cpuinfo("AuthenticAMD", 23, 1, "fma avx avx2", 2000.0, [(0, 0)]), threads=1)
    assert (zen1.fma_units, zen1.simd_lanes) == (1, 8)
    zen4 = sbs.cpu_peak(_cpuinfo("AuthenticAMD", 25, 17, "fma avx avx2 avx512f", 2000.0, [(0, 0)]), threads=1)
    assert (zen4.fma_units, zen4.simd_lanes) == (1, 16)
    sse = sbs.cpu_peak(_cpuinfo("GenuineIntel", 6, 23, "sse sse2", 2000.0, [(0, 0)]), threads=1)
    assert (sse.fma_units, sse.simd_lanes) == (1, 4)


def test_no_processor_entries(sbs):
    with pytest.raises(ValueError):
        sbs.cpu_peak("", threads=1)


def test_clock_from_a_dependent_chain_is_cycles_over_seconds(sbs):
    assert sbs.clock_from_times(10**8, 0.15) == pytest.approx(2.0)
    assert sbs.clock_from_times(10**8, 0.1, cycles_per_iteration=6) == pytest.approx(6.0)
    for bad in ((0, 1.0), (10, 0.0)):
        with pytest.raises(ValueError):
            sbs.clock_from_times(*bad)
    runner = doctest.DocTestRunner()
    tests = doctest.DocTestFinder().find(sbs.clock_from_times, globs=vars(sbs))
    for t in tests:
        runner.run(t)
    assert tests and runner.tries > 0 and runner.failures == 0


def test_a_measured_clock_replaces_the_stated_one_in_the_peak(sbs, monkeypatch):
    clock = {"ghz": 3.3, "how": "a test reading"}
    nominal = sbs.this_cpu_peak(1)
    peak = sbs.this_cpu_peak(1, clock)
    assert peak.ghz == 3.3 and peak.gflops == pytest.approx(nominal.gflops * 3.3 / nominal.ghz)
    assert peak.how["clock"].startswith("measured in this run: 3.300 GHz (a test reading)")
    assert "stated:" in peak.how["clock"]


def test_measure_clock_reads_one_clock_per_thread(sbs):
    pytest.importorskip("numba")
    c = sbs.measure_clock(2, seconds=0.002, repeats=3)
    # Only the shape and a physically possible range: the value depends on the machine and its load
    # (a contended core reads low), which is why the benches print the per-thread figures beside it.
    assert len(c["per_thread_ghz"]) == 2 and 0.1 < c["ghz"] < 7.0 and 0.1 < c["unrolled_ghz"] < 7.0
    assert isinstance(c["agree"], bool) and "3 cycles an iteration" in c["how"]
