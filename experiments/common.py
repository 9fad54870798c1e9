"""What every experiment script shares: the repository's paths, one argument grammar, timing, the hardware line.

Scripts are run as files from the repository root, ``python experiments/AREA/script.py ...``. Python then puts
the script's own folder first on ``sys.path`` (so a script imports its area's siblings by name), not the
repository root, so each script starts with the two lines that make ``experiments``, ``jaxdet`` and ``jaxhand``
importable from a checkout, installed or not::

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root
    from experiments import common

Arguments: every script takes ``--key=value`` (and a bare ``--flag``). Scripts with a fixed set of options
declare them on :func:`parser` (argparse: ``--key value`` works too, ``--help`` lists them); the large benchmark
scripts whose options are read where they are used take :func:`flags`, the same grammar as a dict.

Timing: :func:`time_calls` times calls one at a time after warm-up calls, each waited for by ``sync`` (for JAX:
:func:`block`), and returns the median, mean and minimum. :func:`hardware` is the line a result file starts
with: GPU name and memory (nvidia-smi), JAX's device kind, the CPU model and core count, JAX / jaxlib / Python
versions, ``XLA_FLAGS``, the date and the git commit.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Iterable

ROOT = Path(__file__).resolve().parents[1]
"""The repository root."""
RESULTS = ROOT / "experiments" / "results"
"""Result files: ``RESULTS / AREA`` holds the current ones (named in experiments/README.md), ``archive/`` the rest."""

if str(ROOT) not in sys.path:  # imported some other way than by a script's first lines: same effect
    sys.path.insert(0, str(ROOT))


# ----------------------------------------------------------------------------------------------------------- args

def parser(doc: str | None = None, **kw) -> argparse.ArgumentParser:
    """An ``argparse.ArgumentParser`` whose ``--help`` prints the script's docstring ``doc`` as written."""
    kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
    return argparse.ArgumentParser(description=doc, **kw)


def flags(argv: Iterable[str] | None = None, repeat: Iterable[str] = ()) -> dict:
    """``--key=value`` -> ``{"key": "value"}`` and a bare ``--flag`` -> ``{"flag": "1"}``, for ``argv``
    (default ``sys.argv[1:]``). Keys named in ``repeat`` may be given several times and map to the list of their
    values in order (``--set a=1 --set b=2`` is not this form: write ``--set=a=1 --set=b=2``). A later value of
    any other key wins. Values stay strings; the script converts them where it reads them."""
    out: dict = {k: [] for k in repeat}
    for a in sys.argv[1:] if argv is None else argv:
        k, eq, v = a.lstrip("-").partition("=")
        v = v if eq else "1"
        if k in out and isinstance(out[k], list):
            out[k].append(v)
        else:
            out[k] = v
    return out


# --------------------------------------------------------------------------------------------------------- timing

def block(x):
    """Wait for every array in the pytree ``x`` (``jax.block_until_ready``); returns ``x``."""
    import jax

    return jax.block_until_ready(x)


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds per call of the timed calls (the warm-up calls not among them)."""
    times: tuple[float, ...]
    warmup_s: float

    @property
    def median(self) -> float:
        return float(statistics.median(self.times))

    @property
    def mean(self) -> float:
        return float(statistics.fmean(self.times))

    @property
    def min(self) -> float:
        return float(min(self.times))

    def as_dict(self, scale: float = 1e3, unit: str = "ms") -> dict:
        """``{"median_ms": ..., "mean_ms": ..., "min_ms": ..., "reps": n}`` (``scale`` = per second)."""
        return {f"median_{unit}": self.median * scale, f"mean_{unit}": self.mean * scale,
                f"min_{unit}": self.min * scale, "reps": len(self.times)}


def time_calls(fn: Callable[[], object], *, sync: Callable[[object], object] | None = None, warmup: int = 1,
               reps: int = 5, max_s: float | None = None, slow_s: float | None = None) -> Timing:
    """Times ``fn()`` one call at a time: ``warmup`` untimed calls (the first compiles), then up to ``reps``
    timed ones, each followed by ``sync(result)`` (e.g. :func:`block`; None: ``fn`` waits itself) inside its
    time. ``max_s``: stop starting timed calls after that many seconds of them once two are done.
    ``slow_s``: if the warm-up took longer than that, one timed call is enough (a slow CPU case).

    Raises ValueError if ``reps < 1``."""
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    wait = sync or (lambda r: r)
    t = time.perf_counter()
    for _ in range(warmup):
        wait(fn())
    warm = time.perf_counter() - t
    if slow_s is not None and warmup and warm > slow_s:
        reps = 1
    times: list[float] = []
    t_start = time.perf_counter()
    while len(times) < reps and (max_s is None or len(times) < min(2, reps)
                                 or time.perf_counter() - t_start < max_s):
        t = time.perf_counter()
        wait(fn())
        times.append(time.perf_counter() - t)
    return Timing(tuple(times), warm)


# ------------------------------------------------------------------------------------------------------- hardware

def gpu_name(memory: bool = False) -> str:
    """The first GPU as nvidia-smi names it (``"NVIDIA H100 80GB HBM3"``; with ``memory`` its total memory
    after a comma), or ``"none"`` where there is no nvidia-smi or no GPU."""
    query = "name,memory.total" if memory else "name"
    try:
        out = subprocess.run(["nvidia-smi", f"--query-gpu={query}", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20).stdout.strip()
    except Exception:  # noqa: BLE001 - a description, best effort
        return "none"
    return out.splitlines()[0] if out else "none"


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit() -> str:
    """The checkout's commit (``"unknown"`` outside a git checkout, as on a device machine's copy)."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
    except Exception:  # noqa: BLE001
        return "unknown"
    return out or "unknown"


def hardware(jax_devices: bool = True) -> dict:
    """The machine a result was taken on, as one dict: ``card`` (nvidia-smi), ``device_kind`` / ``backend`` /
    ``device_count`` (JAX; left out with ``jax_devices=False``, which does not import JAX), ``cpu``,
    ``cpu_count``, ``jax``, ``jaxlib``, ``python``, ``xla_flags``, ``date`` (UTC), ``commit``."""
    info = {"card": gpu_name(memory=True), "cpu": cpu_name(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": git_commit()}
    from importlib import metadata

    for pkg in ("jax", "jaxlib"):
        try:
            info[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            info[pkg] = "not installed"
    if jax_devices:
        import jax

        devs = jax.devices()
        info.update(backend=jax.default_backend(), device_count=len(devs),
                    device_kind=getattr(devs[0], "device_kind", str(devs[0])))
    return info


def emitter(filename: str) -> Callable[..., None]:
    """``emit(**fields)``: prints the fields as one JSON line and, when ``$OUT`` is set, appends the line to
    ``$OUT/filename`` as it goes (a run cut short keeps what it measured)."""
    import json

    def emit(**kw) -> None:
        line = json.dumps(kw)
        print(line, flush=True)
        if os.environ.get("OUT"):
            with open(os.path.join(os.environ["OUT"], filename), "a") as fh:
                fh.write(line + "\n")

    return emit
