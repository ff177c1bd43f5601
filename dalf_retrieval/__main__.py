"""``python -m dalf_retrieval`` runs the CLI."""

from .cli import app

app()
