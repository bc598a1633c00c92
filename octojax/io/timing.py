"""Wall time per pipeline stage, with JAX's compilation time counted apart."""

from __future__ import annotations

import time
from contextlib import contextmanager

import jax

_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class StageTimer:
    """``with timer.stage("poisson"): ...`` records seconds per stage in ``wall`` and the
    part of them JAX spent tracing and compiling in ``compile`` (from ``jax.monitoring``);
    ``wall - compile`` is the warm run time."""

    def __init__(self):
        self.wall: dict[str, float] = {}
        self.compile: dict[str, float] = {}
        self._current: str | None = None

    def _listener(self, event: str, duration: float, **_) -> None:
        if self._current is not None and event in _COMPILE_EVENTS:
            self.compile[self._current] = self.compile.get(self._current, 0.0) + duration

    @contextmanager
    def stage(self, name: str):
        self._current = name
        self.compile.setdefault(name, 0.0)
        jax.monitoring.register_event_duration_secs_listener(self._listener)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.wall[name] = self.wall.get(name, 0.0) + time.perf_counter() - t0
            jax.monitoring.unregister_event_duration_listener(self._listener)
            self._current = None

    def summary(self) -> dict:
        return {"wall_s": dict(self.wall), "compile_s": dict(self.compile),
                "warm_s": {k: max(self.wall[k] - self.compile.get(k, 0.0), 0.0)
                           for k in self.wall},
                "total_wall_s": sum(self.wall.values()),
                "total_compile_s": sum(self.compile.values())}
