"""Where a batch run's time goes: phase timers and JAX's compilation events.

``JAXCAL_BATCH_PROFILE=1`` makes ``jaxcal batch`` print one line to stderr at its end,
``jaxcal batch profile: {...}`` (JSON): seconds since the process started at the command's
entry (``startup_s``: interpreter, imports, argument parsing), then the seconds spent in each
phase (``read_s`` corners files, ``calibrate_s`` the batched fits with their compilation,
``annotate_s`` the projection uncertainty of every result, ``write_s`` the files; each also
as this process's CPU seconds, ``*_cpu_s``), and JAX's
own compilation events (``jax.monitoring``): ``trace_s`` (Python to jaxpr), ``lower_s`` (jaxpr
to StableHLO), ``compile_s`` (XLA compilation, or a load from the persistent cache), summed
over every program of the process and, for worker processes, of each worker
(``workers``). ``benchmarks/bench_batch_cli.py --profile`` collects them.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator

ENV = "JAXCAL_BATCH_PROFILE"
_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
}
_jax_times: dict[str, float] = {}
_listening: list[bool] = []


def enabled() -> bool:
    return os.environ.get(ENV, "") not in ("", "0")


_by_program: dict[str, float] = {}


def _on_event(event: str, duration: float, **kw: object) -> None:
    key = _EVENTS.get(event)
    if key is not None:
        _jax_times[key] = _jax_times.get(key, 0.0) + float(duration)
        name = f"{key[:-2]} {kw.get('fun_name')}"
        _by_program[name] = _by_program.get(name, 0.0) + float(duration)


def top_programs(n: int = 12) -> dict[str, float]:
    """The ``n`` largest (phase, program) times: where tracing and compilation went."""
    top = sorted(_by_program.items(), key=lambda kv: -kv[1])[:n]
    return {k: round(v, 3) for k, v in top}


def listen() -> None:
    """Start summing JAX's compilation events of this process (once)."""
    if _listening:
        return
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_event)
    _listening.append(True)


def jax_times() -> dict[str, float]:
    """The compilation events summed so far (``trace_s``, ``lower_s``, ``compile_s``)."""
    return {k: round(_jax_times.get(k, 0.0), 4) for k in _EVENTS.values()}


def process_age_s() -> float | None:
    """Seconds since this process started (Linux ``/proc``; None elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/stat") as f:
            btime = next(int(x.split()[1]) for x in f if x.startswith("btime"))
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    return time.time() - (btime + start_ticks / os.sysconf("SC_CLK_TCK"))


class Phases:
    """Accumulated seconds per named phase (``with phases("read"): ...``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            for key, dt in ((f"{name}_s", time.perf_counter() - t0),
                            (f"{name}_cpu_s", time.process_time() - c0)):
                self.seconds[key] = self.seconds.get(key, 0.0) + dt

    def report(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in self.seconds.items()}
