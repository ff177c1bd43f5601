"""The retrieval benchmark, a client of the engine: the dataset convention (``dataset``),
Accuracy@K and AUC (``metrics``), the named configurations (``config``: the engine's and the
paper's protocol), the runner that builds an engine index per method and queries it through
the engine's query path (``runner``), plots, the deformable-object dataset generator
(``synth``, ``hard``), the demo (``demo``) and the engine's speed benchmarks (``speed``,
``scale``, ``defaults``, ``serve_load``)."""

from .config import BenchmarkConfig, protocol


def __getattr__(name: str):
    """``run_benchmark``, imported on first use: the runner imports the engine, which the
    command line's options (``BenchmarkConfig``'s defaults) do not need."""
    if name == "run_benchmark":
        from .runner import run_benchmark

        return run_benchmark
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["BenchmarkConfig", "protocol", "run_benchmark"]
