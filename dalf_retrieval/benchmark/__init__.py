"""The retrieval benchmark, a client of the engine: the dataset convention (``dataset``),
Accuracy@K and AUC (``metrics``), the runner that builds an engine index per method and
queries it through the engine's query path (``runner``), plots, the deformable-object
dataset generator (``synth``) and the engine's speed benchmark (``speed``)."""

from .runner import PAPER_SAMPLE, PAPER_VOCABULARY, run_benchmark

__all__ = ["PAPER_SAMPLE", "PAPER_VOCABULARY", "run_benchmark"]
