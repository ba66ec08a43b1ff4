"""Helpers for timing our code beside its anchor (the original implementation) in one run.

The bench scripts import this module from their own folder; it does nothing at import. Run as a script it
measures the matmul ceiling in a fresh process under whichever interpreter runs it (so the ceiling is
that of the torch build a side uses):

    python bench/sidebyside.py --ceiling --threads 2 [--n 3072]

Peak FP32 FMA throughput of this CPU: ``peak_fp32_gflops`` holds the arithmetic and ``cpu_peak`` finds
its factors in ``/proc/cpuinfo`` (and ``lscpu``'s "CPU max MHz" where there is one), saying how each
was found and what was assumed. The clock those state is nominal (a VM) or the maximum boost;
``measure_clock`` measures the one the busy cores run at (a dependent integer chain; needs numba) and
``this_cpu_peak(threads, clock)`` uses it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


# ---------------------------------------------------------------------------------------------- peak FMA


def peak_fp32_gflops(cores: int, ghz: float, fma_units: int, simd_lanes: int) -> float:
    """Theoretical FP32 peak in GFLOP/s: cores x GHz x FMA units per core x FP32 lanes per unit x 2.

    The 2 is the multiply and the add of one fused multiply-add.

    >>> peak_fp32_gflops(2, 2.25, 2, 8)  # two Zen 2 cores at 2.25 GHz: 2 x 256-bit FMA pipes each
    144.0
    """
    if cores < 1 or ghz <= 0 or fma_units < 1 or simd_lanes < 1:
        raise ValueError(f"peak needs positive factors, got cores={cores} ghz={ghz} fma={fma_units} "
                         f"lanes={simd_lanes}")
    return cores * ghz * fma_units * simd_lanes * 2


@dataclass(frozen=True)
class CpuPeak:
    cores: int
    ghz: float
    fma_units: int
    simd_lanes: int
    how: dict[str, str] = field(default_factory=dict)

    @property
    def gflops(self) -> float:
        return peak_fp32_gflops(self.cores, self.ghz, self.fma_units, self.simd_lanes)

    def describe(self) -> str:
        return (f"{self.cores} cores x {self.ghz:.3f} GHz x {self.fma_units} FMA units x {self.simd_lanes} FP32 "
                f"lanes x 2 = {self.gflops:.1f} GFLOP/s (" + "; ".join(f"{k}: {v}" for k, v in self.how.items()) + ")")


def _cpuinfo_blocks(text: str) -> list[dict[str, str]]:
    blocks, cur = [], {}
    for line in text.splitlines():
        if not line.strip():
            if cur:
                blocks.append(cur)
            cur = {}
            continue
        key, _, value = line.partition(":")
        cur[key.strip()] = value.strip()
    if cur:
        blocks.append(cur)
    return [b for b in blocks if "processor" in b or "flags" in b]


def _fma_units(vendor: str, family: int, model: int, flags: set[str]) -> tuple[int, int, str]:
    """(FMA units, FP32 lanes per unit, why) from the vendor and the family/model numbers.

    /proc/cpuinfo does not give the FMA pipe count; it follows from the microarchitecture, which the family
    and model identify. Lanes per unit are those of the pipe, which can be narrower than the widest flag.
    """
    widest = 16 if "avx512f" in flags else 8 if "avx" in flags else 4
    isa = "avx512f" if widest == 16 else "avx/avx2" if widest == 8 else "sse only"
    if "fma" not in flags and "avx512f" not in flags:
        return 1, widest, f"no fma flag ({isa}): one multiply and one add pipe assumed, counted as 1 FMA unit"
    if vendor == "AuthenticAMD" and family == 23:
        if model >= 0x30:
            return 2, 8, f"AMD family 23 model {model} = Zen 2: 2 x 256-bit FMA pipes ({isa} flags)"
        return 1, 8, f"AMD family 23 model {model} = Zen/Zen+: 2 x 128-bit FMA pipes = 1 x 256-bit"
    if vendor == "AuthenticAMD" and family == 25:
        if widest == 16:
            return 1, 16, "AMD family 25 with avx512f = Zen 4: AVX-512 runs as two 256-bit halves on 2 pipes"
        return 2, 8, f"AMD family 25 without avx512f = Zen 3: 2 x 256-bit FMA pipes ({isa} flags)"
    if vendor == "AuthenticAMD" and family == 26:
        return 2, widest, f"AMD family 26 = Zen 5: 2 FMA pipes of the {isa} width ASSUMED (mobile parts have 256-bit)"
    if vendor == "GenuineIntel" and widest == 16:
        return 2, 16, "Intel with avx512f: 2 x 512-bit FMA units ASSUMED (some Xeon Silver/Gold 5xxx have 1)"
    if vendor == "GenuineIntel":
        return 2, widest, f"Intel with {isa} + fma: 2 FMA units ASSUMED (Haswell and later)"
    return 2, widest, f"unknown vendor {vendor or '?'} family {family}: 2 FMA units of the {isa} width ASSUMED"


def cpu_peak(cpuinfo: str, threads: int, lscpu: str = "") -> CpuPeak:
    """The factors of this CPU's FP32 FMA peak for ``threads`` threads, from the text of /proc/cpuinfo.

    Cores: threads that share a physical core (SMT) share its FMA units, so the count is
    min(threads, physical cores). Clock: ``lscpu``'s "CPU max MHz" (the boost clock) where it is given,
    else the largest "cpu MHz" of /proc/cpuinfo (a VM shows its nominal clock there; boost may be higher).
    """
    blocks = _cpuinfo_blocks(cpuinfo)
    if not blocks:
        raise ValueError("no processor entries in the cpuinfo text")
    first = blocks[0]
    flags = set(first.get("flags", "").split())
    vendor = first.get("vendor_id", "")
    family = int(first.get("cpu family", "0") or 0)
    model = int(first.get("model", "0") or 0)
    ids = {(b.get("physical id", "0"), b.get("core id", str(i))) for i, b in enumerate(blocks)}
    physical = len(ids)
    cores = max(1, min(threads, physical))
    how = {"cores": f"min({threads} threads, {physical} physical cores by (physical id, core id) in /proc/cpuinfo"
                    f" over {len(blocks)} logical CPUs)"}
    max_mhz = next((float(line.split(":", 1)[1]) for line in lscpu.splitlines()
                    if line.strip().startswith("CPU max MHz:")), 0.0)
    if max_mhz > 0:
        mhz, how["clock"] = max_mhz, f"lscpu 'CPU max MHz' {max_mhz:.0f}"
    else:
        mhz = max(float(b.get("cpu MHz", "0") or 0) for b in blocks)
        how["clock"] = (f"/proc/cpuinfo 'cpu MHz' {mhz:.0f} (lscpu gives no max MHz, as in a VM: the nominal "
                        f"clock; a boost clock would raise the peak)")
    if mhz <= 0:
        raise ValueError("no clock in lscpu or /proc/cpuinfo")
    units, lanes, why = _fma_units(vendor, family, model, flags)
    how["FMA units x lanes"] = why
    return CpuPeak(cores=cores, ghz=mhz / 1000, fma_units=units, simd_lanes=lanes, how=how)


def this_cpu_peak(threads: int, clock: dict | None = None) -> CpuPeak:
    """This CPU's peak; with ``clock`` (:func:`measure_clock`'s result) at the measured clock instead of the
    nominal or boost clock that /proc/cpuinfo and lscpu state."""
    with open("/proc/cpuinfo") as f:
        cpuinfo = f.read()
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    except OSError:
        lscpu = ""
    peak = cpu_peak(cpuinfo, threads, lscpu)
    if clock is None:
        return peak
    how = dict(peak.how)
    how["clock"] = (f"measured in this run: {clock['ghz']:.3f} GHz ({clock['how']}); stated: {how['clock']}")
    return replace(peak, ghz=clock["ghz"], how=how)


# Each iteration of the chain below is a shift, an xor and an add, each depending on the one before: one
# cycle of latency each on every x86 core of the last 15 years (and on Arm's big cores), whatever the
# clock or the width of the vector units. So its time gives the clock the core runs at, boost included,
# where /proc/cpuinfo in a VM shows only the nominal one.
CHAIN_CYCLES = 3


def _chains():
    import numba

    @numba.njit(nogil=True, cache=False)
    def chain(n, x):
        for i in range(n):
            x = (x ^ (x >> 1)) + i
        return x

    @numba.njit(nogil=True, cache=False)
    def chain2(n, x):  # the same chain unrolled twice: 2 x CHAIN_CYCLES an iteration if the model holds
        for i in range(n):
            x = (x ^ (x >> 1)) + i
            x = (x ^ (x >> 1)) + i
        return x

    chain(16, 1)
    chain2(16, 1)
    return chain, chain2


def clock_from_times(iterations: int, seconds: float, cycles_per_iteration: int = CHAIN_CYCLES) -> float:
    """GHz of a core that ran ``iterations`` of a dependent chain of ``cycles_per_iteration`` in ``seconds``.

    >>> round(clock_from_times(10**8, 0.15), 3)  # 3e8 cycles in 0.15 s
    2.0
    """
    if iterations < 1 or seconds <= 0:
        raise ValueError(f"need iterations >= 1 and seconds > 0, got {iterations}, {seconds}")
    return iterations * cycles_per_iteration / seconds / 1e9


def measure_clock(threads: int, seconds: float = 0.01, repeats: int = 25) -> dict | None:
    """The clock of ``threads`` cores busy at once (as in a timed forward), or ``None`` without numba.

    Calibrated: one short run sets the chain's length so that each timed run takes about ``seconds``;
    each thread keeps its fastest of ``repeats`` short runs (a run the scheduler interrupted only looks
    slower), and each chain's reading is the median over the threads. The twice-unrolled chain is timed
    the same way as a check of the 3-cycle model: if the two disagree by more than 15 %, the reading says
    so. The result (``ghz``) is the larger of the two readings. Like the
    timings, it needs a quiet machine: a core shared with another busy process reads low, and the
    per-thread figures in ``how`` then differ. Resolution: on a 2-vCPU KVM guest (Zen 1, 1.996 GHz
    nominal) repeated readings spread over 1.6-2.2 GHz and the unrolled chain read 5-15 % higher, so
    the reading tells a boost clock (3.3 GHz against 2.25 nominal is +47 %) from the nominal one, and
    nothing finer.
    """
    import threading
    import time

    try:
        chain, chain2 = _chains()
    except ImportError:
        return None

    def best_rate(fn, n: int, cycles: int) -> float:
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(n, 12345)
            best = min(best, time.perf_counter() - t0)
        return clock_from_times(n, best, cycles)

    probe = 10**6
    t0 = time.perf_counter()
    chain(probe, 1)
    n = max(probe, int(probe * seconds / max(time.perf_counter() - t0, 1e-6)))
    results: dict[str, list[float]] = {"chain": [], "chain2": []}

    def work():
        r1, r2 = best_rate(chain, n, CHAIN_CYCLES), best_rate(chain2, n // 2, 2 * CHAIN_CYCLES)
        results["chain"].append(r1)
        results["chain2"].append(r2)

    pool = [threading.Thread(target=work) for _ in range(max(1, threads))]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    single, check = statistics.median(results["chain"]), statistics.median(results["chain2"])
    agree = abs(check - single) <= 0.15 * single
    # Contention only slows a chain down, so the larger reading is nearer the clock; and a peak from the larger
    # clock can only understate a forward's share of it, never overstate it.
    ghz = max(single, check)
    per_thread = ", ".join(f"{g:.3f}" for g in results["chain"])
    how = (f"a dependent shift-xor-add chain, {CHAIN_CYCLES} cycles an iteration, on {len(pool)} threads at once, "
           f"best of {repeats} runs of ~{seconds:g} s each; per thread {per_thread} GHz; the chain unrolled twice "
           f"gives {check:.3f} GHz; the larger is used")
    if not agree:
        how += "; they DISAGREE by > 15 %: the reading is uncertain by that much (contention, or not 3 cycles here)"
    return {"ghz": ghz, "chain_ghz": single, "per_thread_ghz": results["chain"], "unrolled_ghz": check,
            "agree": agree, "how": how}


def matmul_ceiling(threads: int, n: int = 3072, repeats: int = 3) -> float:
    """Best GFLOP/s of an n x n fp32 matmul with ``threads`` torch threads: what this torch build reaches."""
    import time

    import torch

    torch.set_num_threads(threads)
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def fma_share_lines(label: str, gflop: float, seconds: float, peak: CpuPeak, ceiling: float | None) -> str:
    """One line: achieved GFLOP/s and its share of the theoretical peak and of the measured ceiling."""
    rate = gflop / seconds
    s = (f"{label}: {gflop:.1f} GFLOP in {seconds:.2f} s = {rate:.1f} GFLOP/s = {rate / peak.gflops:.2f} of the "
         f"theoretical peak ({peak.gflops:.1f})")
    if ceiling:
        s += f", {rate / ceiling:.2f} of the measured matmul ceiling ({ceiling:.1f})"
    return s


# ------------------------------------------------------------------------------------- processes, stats


def add_interpreter_args(parser: argparse.ArgumentParser, anchor: str) -> None:
    """``--python`` (the interpreter that runs the anchor) and ``--ours-python`` (ours; default: --python)."""
    parser.add_argument("--python", default=None, help=f"interpreter that runs {anchor} (default: this one)")
    parser.add_argument("--ours-python", default=None,
                        help="interpreter that runs ours (default: --python, else this one)")


def load1() -> float:
    return os.getloadavg()[0]


def child_env(pythonpath: str | os.PathLike | None) -> dict[str, str]:
    """The environment of a child whose imports come from ``pythonpath`` (and nothing of ours leaks in)."""
    env = dict(os.environ)
    if pythonpath is None:
        env.pop("PYTHONPATH", None)
    else:
        env["PYTHONPATH"] = str(pythonpath)
    return env


def run_json(cmd: list[str], env: dict[str, str] | None = None, cwd: str | os.PathLike | None = None,
             what: str = "") -> dict:
    """Run a child that prints one JSON object as its last stdout line; raise with its stderr if it fails."""
    res = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env, cwd=cwd)
    if res.returncode != 0:
        raise RuntimeError(f"{what or cmd[1]} failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
    lines = [ln for ln in res.stdout.strip().splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"{what or cmd[1]} printed no JSON:\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    return json.loads(lines[-1])


def ceiling_for(python: str, threads: int, n: int) -> dict:
    return run_json([python, str(Path(__file__)), "--ceiling", "--threads", str(threads), "--n", str(n)],
                    env=child_env(None), what=f"matmul ceiling under {python}")


def spread(values: list[float]) -> str:
    """'median (min-max, n runs)'."""
    if not values:
        return "no runs"
    return (f"{statistics.median(values):.2f} s ({min(values):.2f}-{max(values):.2f}, "
            f"{len(values)} run{'s' if len(values) != 1 else ''})")


def ratio_line(ours: list[float], anchor: list[float], what: str = "wall") -> str:
    m_o, m_a = statistics.median(ours), statistics.median(anchor)
    return f"ratio ours/anchor (median {what}): {m_o:.2f} / {m_a:.2f} = {m_o / m_a:.3f}x"


def side_label(r: dict) -> str:
    """'PYTHON (torch X)' from a child's report."""
    return f"{r.get('python', '?')} (torch {r.get('torch', '?')})"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--ceiling", action="store_true", help="measure the fp32 matmul ceiling and print JSON")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--n", type=int, default=3072)
    a = p.parse_args()
    if not a.ceiling:
        p.error("nothing to do without --ceiling")
    import torch

    print(json.dumps({"gflops": matmul_ceiling(a.threads, a.n), "n": a.n, "threads": a.threads,
                      "python": sys.executable, "torch": torch.__version__}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
